"""Evaluation: the estimator on every target of a BOP split, scored as the paper (ADD(-S),
ACC-0.1) and BOP19 (VSD, MSSD, MSPD) score it, with the classical baseline beside it.

``run`` is ``particlepose evaluate`` and its loop over the targets; ``records`` what it keeps of
each target (the records and the results CSV), ``report`` what it reports (summary.json, the
plot, the table). The scores: ``pose_errors`` (ADD, ADD-S, recall, AUC; the figure up to a
shape's own symmetries, from ``model.data.shape_symmetry``), ``mode_recall`` (the modes' recall@k) and ``bop19``
(with its z-buffer, ``raster``); ``classical`` is the registration baseline and
``cache_fidelity`` measures the latent tables against rendered latents.
"""
