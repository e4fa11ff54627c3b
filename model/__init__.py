"""ParticlePose model package: the SE(3) score-based diffusion pose estimator.

Modules, one concept each: ``se3`` (Lie-group maths), ``vn`` (vector-neuron layers),
``encoder`` (VN point-cloud encoder), ``render`` (partial rendering), ``score_net``
(time embedding, feature MLP, decoder), ``diffusion`` (noise schedule and DSM loss),
``sampler`` (annealed Langevin over particles), ``selection`` (ranking rules),
``config`` (typed configs), ``checkpoint`` (safetensors I/O), ``engine`` (the estimation API),
``data`` (objects, BOP I/O, depth rendering, dataset generation).
"""
