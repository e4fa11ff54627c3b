"""Data for ParticlePose: bundled objects, BOP-format datasets and a synthetic depth renderer.

Modules, one concept each: ``pointcloud`` (camera intrinsics, back-projection, point sampling),
``objects`` (BOP models folders: meshes, models_info, object clouds), ``bop`` (BOP scene files and
a target iterator), ``depth_render`` (CPU z-buffer for posed meshes), ``sensor`` (depth-sensor
noise), ``shape_symmetry`` (the turns
that map a mesh onto itself, exactly or within the depth's noise), ``scene`` (random table-top and free-floating scenes), ``generate`` (the ``make-dataset``
command).

Conventions: a pose maps model coordinates to OpenCV camera coordinates (x right, y down,
z forward). Everything in memory is in metres; BOP files are in millimetres, and the conversion
happens only where files are read or written.
"""

from pathlib import Path

# The bundled objects, model and bundles, beside the packages in a checkout or an editable install.
ASSETS = Path(__file__).resolve().parents[2] / "assets"
