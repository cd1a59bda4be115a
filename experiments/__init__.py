"""Experiments: the command line, trials, campaigns and their analysis."""
