"""Evaluation: the relation metric, matcher pair evaluation, plots, published figures."""
