"""Datasets: the menpo3d sample, the synthetic scan database, evaluation protocols."""
