"""Datasets, file IO and the input pipeline."""
