"""Named pipelines: the sampler, the ICP refinement, the depth check and the second look, chosen together.

``default`` is the service's pipeline: 25 Langevin steps of the sampler of
:class:`~model.inference.sampler.SamplerConfig`'s defaults (η = 1, its score key the denoising error), ICP
onto the depth before the ranking, with half turns of the best-fitting particles and their polish
(:mod:`model.inference.refine`), the depth check weighing it (:mod:`model.inference.verify`), and the ranking by the
score key, the latent distance and the fit residual together (the ``joint`` rule of
:mod:`model.inference.selection`), and a second estimate on the part of the cloud the first explains where
it leaves some unexplained (:mod:`model.inference.second_look`). ``paper`` is the paper's method: 100 steps
of its sampler (:data:`~model.inference.sampler.PAPER`), no ICP, no depth check and no second look, ranked
by the final score norm.
Settings given beside a preset override it: ``--preset paper --refine`` is the paper's sampler
with ICP.

Example:
    >>> p = pipeline("paper")
    >>> p.sampler.step_rule, p.refine, p.verify, p.second_look, p.selection
    ('particle_norm', None, None, None, 'score')
    >>> pipeline("paper", sampler="noise_scale=0.1", refine=True).refine is not None
    True
"""
from __future__ import annotations

from dataclasses import dataclass

from model.network.config import from_settings
from model.inference.refine import RefineConfig
from model.inference.sampler import PAPER, SamplerConfig
from model.inference.second_look import SecondLookConfig
from model.inference.verify import VerifyConfig


@dataclass(frozen=True)
class Pipeline:
    sampler: SamplerConfig
    refine: RefineConfig | None  # None: the sampler's poses are returned as they are
    verify: VerifyConfig | None  # None: the model's key alone ranks
    second_look: SecondLookConfig | None = None  # None: the first estimate is the answer
    # Langevin steps of a full search where a request does not say. 25 for the default, with ICP
    # by lookup and 2 ranking draws: held-out split (time of flight, bin) 84.5 / 84.4% joint at
    # seeds 0 / 77 against 81.0 / 86.3% at 40 steps and 4 draws, own split 99.6 against 99.3%,
    # real frames 85.0 against 84.6% (100 against 99.6% up to the shapes' symmetries), for 0.6 of
    # the steps' time (docs/history/2026-12-21.md, "ICP matches by lookup").
    steps: int = 25
    # The selection rule where a request does not say (model.inference.selection). joint for the default: it
    # was within 1.2 points of the score rule on the training generator's own images and 2.4 to 9.6
    # points above it on held-out sensors and backdrops and on the real frames
    # (docs/history/2026-12-17.md, "Ranking by three keys").
    selection: str = "joint"


PRESETS: dict[str, Pipeline] = {
    "default": Pipeline(SamplerConfig(), RefineConfig(), VerifyConfig(), SecondLookConfig(), steps=25),
    "paper": Pipeline(PAPER, None, None, steps=100, selection="score"),  # the paper's standard configuration
}


def pipeline(preset: str = "default", sampler: str = "", refine: bool | None = None,
             verify: bool | None = None, icp: str = "", second_look: bool | None = None) -> Pipeline:
    """The preset with overrides: ``sampler`` settings (``FIELD=VALUE,...``) over its sampler, ICP,
    the depth check and the second look turned on or off where ``refine``, ``verify`` or
    ``second_look`` is not ``None``, and
    ``icp`` settings over its ICP (``iterations=5``; they apply where ICP is on).
    Raises ``ValueError`` naming an unknown preset or setting."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset '{preset}': expected one of {', '.join(PRESETS)}")
    base = PRESETS[preset]
    icp_config = from_settings(RefineConfig, icp, base=base.refine or RefineConfig())
    return Pipeline(
        sampler=from_settings(SamplerConfig, sampler, base=base.sampler),
        refine=(base.refine and icp_config) if refine is None else (icp_config if refine else None),
        verify=base.verify if verify is None else (VerifyConfig() if verify else None),
        second_look=base.second_look if second_look is None else (SecondLookConfig() if second_look else None),
        steps=base.steps,
        selection=base.selection,
    )
