"""Evaluation of grasp generators on held-out objects: the paper's success / diversity / efficiency / PF-DF
tables (metrics), the conditions a model is run under, the baselines."""
