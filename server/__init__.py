"""The ParticlePose gRPC service (``particlepose serve``): see :mod:`server.app`."""
