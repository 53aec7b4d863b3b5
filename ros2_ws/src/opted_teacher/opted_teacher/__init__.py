"""Privileged driving teacher: attention policy, PPO training and the Lambda labelling function."""
