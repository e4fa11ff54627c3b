"""Inference: the stages that turn an observed cloud into ranked poses, and the estimator that
runs them. The order of the stages is drawn in ``docs/design.md``."""
