"""Actor service: Ray actors that step Gymnasium envs and publish trajectories over Zenoh."""
