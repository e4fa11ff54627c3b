"""Training: the score model's stages (``train``, ``train-head``, ``adapt-encoder``), their data,
the latent tables a bundle ships, and ``fit``, which runs them all for a user's objects."""
