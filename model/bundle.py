"""Model bundles: the unit a user fits, ships and serves.

A bundle is a folder with ``bundle.json``::

    {"name": "ycbv", "description": "...", "checkpoint": "model", "objects": "objects",
     "training_data": "...", "figures": {"real YCB-V frames, ACC-0.1 by score": "..."}}

``checkpoint`` names the weights (``model.safetensors`` + ``model.json``, with the latent tables
in ``model.latents/``) and ``objects`` a BOP models folder, both relative to the bundle folder
(a bundle may point at objects or weights outside it, as ``default`` does). ``report.md`` beside
it holds the bundle's evaluation.

Bundled ones live in ``assets/bundles/NAME`` (or ``$PARTICLEPOSE_BUNDLES/NAME``); ``--model NAME|DIR``
selects one.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

# An installed package (the container's) has no assets beside it: PARTICLEPOSE_BUNDLES says where they are.
BUNDLES = Path(os.environ.get("PARTICLEPOSE_BUNDLES", Path(__file__).resolve().parent.parent / "assets" / "bundles"))
MANIFEST = "bundle.json"


class BundleError(ValueError):
    """A bundle that cannot be used, with the file and the reason."""


@dataclass(frozen=True)
class Bundle:
    name: str
    folder: Path
    checkpoint: Path  # without suffix: CHECKPOINT.safetensors and CHECKPOINT.json
    objects: Path  # a BOP models folder
    description: str = ""
    training_data: str = ""
    figures: dict[str, str] = field(default_factory=dict)

    @property
    def report(self) -> Path:
        return self.folder / "report.md"


def load_bundle(folder: Path) -> Bundle:
    """The bundle in ``folder``; BundleError names the file and what is wrong with it."""
    manifest = Path(folder) / MANIFEST
    if not manifest.is_file():
        raise BundleError(f"{manifest}: no bundle manifest (a bundle folder holds {MANIFEST})")
    try:
        spec = json.loads(manifest.read_text())
    except json.JSONDecodeError as e:
        raise BundleError(f"{manifest}: not JSON ({e})") from None
    missing = [k for k in ("name", "checkpoint", "objects") if k not in spec]
    if missing:
        raise BundleError(f"{manifest}: missing {', '.join(missing)}")
    checkpoint = (manifest.parent / spec["checkpoint"]).resolve()
    objects = (manifest.parent / spec["objects"]).resolve()
    if not checkpoint.with_suffix(".safetensors").is_file():
        raise BundleError(f"{manifest}: checkpoint {checkpoint}.safetensors does not exist")
    if not (objects / "models_info.json").is_file():
        raise BundleError(f"{manifest}: objects {objects} is not a BOP models folder (no models_info.json)")
    return Bundle(name=spec["name"], folder=manifest.parent.resolve(), checkpoint=checkpoint, objects=objects,
                  description=spec.get("description", ""), training_data=spec.get("training_data", ""),
                  figures=dict(spec.get("figures", {})))


def checkpoint_of(model: str | None, checkpoint: Path) -> Path:
    """The checkpoint a command uses: the ``--model`` bundle's when one is named, else ``checkpoint``."""
    return checkpoint if model is None else resolve_bundle(model).checkpoint


def bundled() -> list[Bundle]:
    """Every bundle under assets/bundles, by name."""
    return sorted((load_bundle(p) for p in BUNDLES.iterdir() if (p / MANIFEST).is_file()), key=lambda b: b.name)


def resolve_bundle(name_or_dir: str | Path) -> Bundle:
    """A bundled name (``default``, ``generalist``, ``ycbv``) or a bundle folder."""
    path = Path(name_or_dir)
    if (path / MANIFEST).is_file():
        return load_bundle(path)
    if (BUNDLES / str(name_or_dir) / MANIFEST).is_file():
        return load_bundle(BUNDLES / str(name_or_dir))
    names = ", ".join(b.name for b in bundled())
    raise BundleError(f"--model {name_or_dir}: neither a bundled model ({names}) nor a folder with {MANIFEST}")


# ------------------------------------------------------------------------------ `particlepose models`


def add_arguments(p) -> None:
    p.add_argument("--json", action="store_true", help="print the bundles as JSON")


def run(args) -> int:
    bundles = bundled()
    if args.json:
        print(json.dumps([{"name": b.name, "description": b.description, "checkpoint": str(b.checkpoint),
                           "objects": str(b.objects), "training_data": b.training_data, "figures": b.figures}
                          for b in bundles], indent=2))
        return 0
    from model.data.objects import read_models_info

    for b in bundles:
        ids = sorted(read_models_info(b.objects / "models_info.json"))
        print(f"{b.name}: {b.description}")
        print(f"  objects: {len(ids)} ({', '.join(map(str, ids))}) in {b.objects}")
        if b.training_data:
            print(f"  trained on: {b.training_data}")
        for label, value in b.figures.items():
            print(f"  {label}: {value}")
        if b.report.is_file():
            print(f"  report: {b.report}")
    return 0
