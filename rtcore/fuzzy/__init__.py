"""Fuzzy probabilities and the fuzzy fault tree of the paper's Section V (Eqs. 28-39): pure maths."""
