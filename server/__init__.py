"""The ParticlePose gRPC server (``particlepose serve``): see :mod:`server.app`."""
