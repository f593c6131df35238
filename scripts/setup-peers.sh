#!/usr/bin/env bash
# Virtualenvs of the peer systems benchmarks/bench_peers.py compares trulyppo with, one per peer,
# because their pins conflict with the project's venv (.venv):
#
#   sf      Sample Factory 2.1.1 and its sf_examples.mujoco: numpy<2 and gymnasium<1.0, so
#           gymnasium 0.29 (Hopper-v4; v5 came with gymnasium 1.0)
#   rllib   ray[rllib] at the project's Ray version (the same Ray as trulyppo's), which pins
#           gymnasium==1.2.2 (the project has 1.4.0); Hopper-v5
#   cleanrl CleanRL 1.2.0's ppo_continuous_action.py (the gymnasium version of the script, in
#           the wheel as cleanrl/ppo_continuous_action.py): gymnasium 0.29 (its vector API's
#           "final_info"; Hopper-v4), numpy<2, tensorboard. The wheel says Requires-Python <3.11
#           and pins gym==0.23.1, pygame==2.1.0, moviepy, huggingface-hub<0.12 ...; the script
#           imports none of those, so it is installed with --no-deps --ignore-requires-python
#           after what it does import (pip without those flags finds only the 2021 release 0.4.8,
#           a gym<=0.22 / pybullet script)
#
# Each venv pins torch==2.13.0, installed first (the project's version; an unpinned torch would
# resolve to PyPI's multi-GB CUDA build). Nothing is installed into .venv, nothing system-wide.
# Idempotent: an existing venv is reused and pip only installs what is missing.
#
#   bash scripts/setup-peers.sh              every peer, into .venv-peers/<name>
#   bash scripts/setup-peers.sh sf rllib     only these
#   PEERS_DIR=/elsewhere PYTHON=python3.11 bash scripts/setup-peers.sh
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
PEERS_DIR=${PEERS_DIR:-.venv-peers}
TORCH=torch==2.13.0
RAY_VERSION=$(sed -n 's/.*"ray\[default\]==\([0-9.]*\)".*/\1/p' pyproject.toml | head -1)
# the project's MuJoCo too, so every system steps the same simulator build
MUJOCO_VERSION=$(sed -n 's/.*"mujoco==\([0-9.]*\)".*/\1/p' pyproject.toml | head -1)
[ -n "$RAY_VERSION" ] || { echo "error: no ray[default]==X pin in pyproject.toml" >&2; exit 1; }
[ -n "$MUJOCO_VERSION" ] || { echo "error: no mujoco==X pin in pyproject.toml" >&2; exit 1; }

# pip arguments of each peer (torch is installed before them)
peer_packages() {
    case $1 in
        sf) echo "sample-factory==2.1.1 gymnasium[mujoco]>=0.29,<1.0 mujoco==$MUJOCO_VERSION numpy<2" ;;
        rllib) echo "ray[rllib]==$RAY_VERSION gymnasium[mujoco] mujoco==$MUJOCO_VERSION" ;;
        cleanrl) echo "gymnasium[mujoco]==0.29.1 mujoco==$MUJOCO_VERSION numpy<2 tensorboard" ;;
        *) echo "error: unknown peer '$1' (sf, rllib, cleanrl)" >&2; return 1 ;;
    esac
}

# a module each venv must import afterwards (the check that the install works)
peer_check() {
    case $1 in
        sf) echo "import sample_factory, sf_examples.mujoco.train_mujoco, gymnasium as g, mujoco; assert mujoco.__version__ == '$MUJOCO_VERSION'; g.make('Hopper-v4')" ;;
        cleanrl) echo "import cleanrl.ppo_continuous_action, torch.utils.tensorboard, gymnasium as g, mujoco; assert mujoco.__version__ == '$MUJOCO_VERSION'; g.make('Hopper-v4')" ;;
        rllib) echo "import ray, ray.rllib, gymnasium as g; assert ray.__version__ == '$RAY_VERSION'; import mujoco; assert mujoco.__version__ == '$MUJOCO_VERSION'; g.make('Hopper-v5')" ;;
    esac
}

setup_peer() {
    local name=$1 venv="$PEERS_DIR/$1" pkgs
    pkgs=$(peer_packages "$name")
    if [ ! -x "$venv/bin/python" ]; then
        echo "creating $venv"
        mkdir -p "$PEERS_DIR"
        "$PY" -m venv "$venv"
    fi
    echo "$name: $TORCH, then $pkgs"
    "$venv/bin/pip" install --quiet --disable-pip-version-check "$TORCH"
    # shellcheck disable=SC2086  # word splitting of the package list is intended
    "$venv/bin/pip" install --quiet --disable-pip-version-check "$TORCH" $pkgs
    if [ "$name" = cleanrl ]; then
        "$venv/bin/pip" install --quiet --disable-pip-version-check --no-deps \
            --ignore-requires-python cleanrl==1.2.0
    fi
    "$venv/bin/python" -c "$(peer_check "$name")"
    echo "$name: ok ($venv/bin/python)"
}

peers=("$@")
[ ${#peers[@]} -gt 0 ] || peers=(sf rllib cleanrl)
for p in "${peers[@]}"; do
    setup_peer "$p"
done
