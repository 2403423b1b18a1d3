"""Experiments on simulated target environments (`fleet experiments run`)."""
