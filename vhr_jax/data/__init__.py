"""Labelled frames for training and evaluation: the streaming generator, the replay buffer, fixed evaluation sets."""
