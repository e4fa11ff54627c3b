"""ParticlePose's method: an SE(3) score-based diffusion pose estimator, in layers.

``se3`` and ``vn`` hold the maths every layer uses. Above them, one package a layer, each
importing only the ones below it (the contract in ``pyproject.toml``, checked by CI):

- ``data``: object models, BOP files, the synthetic renderer and sensor models;
- ``network``: the encoder, the score head, the noise schedule, checkpoints and bundles;
- ``inference``: the estimation stages and the :class:`~model.inference.estimator.PoseEstimator`
  that runs them in order;
- ``evaluation``: scoring estimates on a BOP split;
- ``training``: the training stages and ``fit``, which ends in an evaluation.

``docs/design.md`` draws the data flow of one request through these packages.
"""
