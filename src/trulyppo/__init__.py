"""trulyppo: Truly Proximal Policy Optimization as a distributed actor-learner service."""

__version__ = "0.1.0"


def pin_threads() -> None:
    """One BLAS and one torch thread in this process.

    The matrices are tiny (64 x 64) and the actors and the learner share the cores, so BLAS
    thread pools only add synchronisation and oversubscription (4-15x slower on 2 cores).
    Called by the learner and by every actor; idempotent.
    """
    import threadpoolctl
    import torch

    threadpoolctl.threadpool_limits(1)
    torch.set_num_threads(1)
