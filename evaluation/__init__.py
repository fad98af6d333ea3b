"""Evaluation, benchmarks and the dataset builder: commands that run the tracker over many frames."""
