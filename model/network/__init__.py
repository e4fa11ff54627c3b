"""The network: the vector-neuron encoder, the score head, the noise schedule, and how trained
weights are stored (checkpoints) and shipped (bundles)."""
