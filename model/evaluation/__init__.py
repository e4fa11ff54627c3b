"""How estimates are scored: BOP19's pose errors and recalls."""
