"""Evaluation: the estimator on every target of a BOP split, scored as the paper (ADD(-S),
ACC-0.1) and BOP19 (VSD, MSSD, MSPD) score it, with the classical baseline beside it."""
