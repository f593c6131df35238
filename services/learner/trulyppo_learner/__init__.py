"""Learner service: assembles batches, runs the surrogate update, broadcasts weights over Zenoh."""
