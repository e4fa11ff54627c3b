"""Model bundles: the unit a user fits, ships and serves.

A bundle is a folder with ``bundle.json``::

    {"name": "ycbv", "description": "...", "checkpoint": "model", "objects": "objects",
     "training_data": "...", "figures": {"BOP19 AR / ACC-0.1 ... on real YCB-V frames, ...": "0.736 / 84.4% ..."}}

``checkpoint`` names the weights (``model.safetensors`` + ``model.json``, with the latent tables
in ``model.latents/``) and ``objects`` a BOP models folder, both relative to the bundle folder
(a bundle may point at objects or weights outside it, as ``default`` does). ``figures`` holds
today's figures only, by label; ``report.md`` beside it holds the bundle's evaluation and its
earlier figures.

Bundled ones live in ``assets/bundles/NAME`` (or ``$PARTICLEPOSE_BUNDLES/NAME``); ``--model NAME|DIR``
selects one.
"""
from __future__ import annotations

import json
import os
import textwrap
from dataclasses import dataclass, field
from pathlib import Path

from model.data import ASSETS

# An installed package (the container's) has no assets beside it: PARTICLEPOSE_BUNDLES says where they are.
BUNDLES = Path(os.environ.get("PARTICLEPOSE_BUNDLES", ASSETS / "bundles"))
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
                           "objects": str(b.objects), "training_data": b.training_data, "figures": b.figures,
                           "report": str(b.report) if b.report.is_file() else None,
                           "near_symmetries": {str(i): near.to_json() for i, near in near_symmetries_of(b).items()}}
                          for b in bundles], indent=2))
        return 0
    print("\n\n".join(describe(b) for b in bundles))
    return 0


def describe(bundle: Bundle) -> str:
    """The block ``particlepose models`` prints for a bundle: its objects, its training data, the
    figures of its ``bundle.json`` and where its report is (which keeps the earlier figures)."""
    names = _object_names(bundle.objects)
    # A NUL joins each id to its name, so that the wrap (at spaces only) never parts them.
    objects = ", ".join(f"{i}\0{name}".rstrip("\0") for i, name in names.items())
    lines = [bundle.name + (f": {bundle.description}" if bundle.description else ""),
             textwrap.fill(f"objects: {len(names)} ({objects}) in {_shown(bundle.objects)}", width=100,
                           initial_indent="  ", subsequent_indent="    ", break_long_words=False,
                           break_on_hyphens=False).replace("\0", " "),
             textwrap.fill(f"near-symmetries {near_listing(near_symmetries_of(bundle))}", width=100,
                           initial_indent="  ", subsequent_indent="    ", break_long_words=False,
                           break_on_hyphens=False),
             f"  training data: {bundle.training_data or 'not recorded'}",
             "  figures:" if bundle.figures else "  figures: none recorded",
             *(f"    {label}: {value}" for label, value in bundle.figures.items()),
             f"  report: {_shown(bundle.report) if bundle.report.is_file() else 'none'}"]
    return "\n".join(lines)


def near_symmetries_of(bundle: Bundle) -> dict:
    """Id -> the near-symmetries of each of the bundle's objects
    (:func:`~model.data.shape_symmetry.near_symmetries`): read where ``build-tables`` left them
    beside the bundle's tables, else found now (about 0.1-1.6 s an object)."""
    from model.data.objects import load_models
    from model.data.shape_symmetry import cached_near_symmetries
    from model.network.checkpoint import tables_beside

    return {i: cached_near_symmetries(m, (tables_beside(bundle.checkpoint),)) for i, m in load_models(bundle.objects).items()}


def near_listing(near: dict) -> str:
    """``near_symmetries_of``'s objects as ``within T mm: N objects (turns: id:count ...; free axes:
    id ...)``, or ``none``."""
    tolerance = next(iter(near.values())).tolerance_mm if near else 0.0
    turns = " ".join(f"{i}:{len(n.turns)}" for i, n in near.items() if len(n.turns))
    axes = " ".join(str(i) for i, n in near.items() if n.free_axis is not None)
    listed = sum(n.count > 0 for n in near.values())
    if not listed:
        return f"within {tolerance:g} mm: none"
    return (f"within {tolerance:g} mm: {listed} object{'s' if listed != 1 else ''} (turns: {turns or 'none'}; "
            f"free axes: {axes or 'none'})")


def _object_names(objects: Path) -> dict[int, str]:
    """Id -> name of every object of a BOP models folder: its models_names.json entry, else its
    models_info.json ``ycb_name`` (YCB-V's), else empty."""
    from model.data.objects import MODELS_NAMES, read_models_info

    info = read_models_info(objects / "models_info.json")
    names_file = objects / MODELS_NAMES
    names = {int(k): v for k, v in json.loads(names_file.read_text()).items()} if names_file.is_file() else {}
    return {i: names.get(i, info[i].get("ycb_name", "")) for i in sorted(info)}


def _shown(path: Path) -> str:
    """``path`` relative to the working directory where it lies below it, else as it is."""
    return str(path.relative_to(Path.cwd())) if path.is_relative_to(Path.cwd()) else str(path)
