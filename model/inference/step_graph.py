"""The latent cache's Langevin step as one ONNX Runtime graph, for CPUs.

On 2 CPU cores a step of one request's 20 particles costs more in calls than in arithmetic: a
few dozen small tensor operations around twelve matrix products, the object latent looked up in
the tables (:func:`~model.inference.latent_cache.packed_latents`), the score head
(:meth:`ScoreModel.score <model.network.score_model.ScoreModel.score>`) and the move
(:func:`~model.inference.sampler.langevin_update`). Traced once into an ONNX graph, the same
functions with the same weights run in ONNX Runtime in 0.6–0.7 of eager PyTorch's time
(docs/evaluation.md, "Speed on 2 CPU cores"); the results differ by float rounding only.

The graph is traced per model and direction grid: the grid's candidates are constants of it, the
tables of the batch's objects an input (:class:`~model.inference.latent_cache.PackedTables`), so one
graph serves every object. Only the ``sigma2`` step rule is traced: its step size depends on the
time alone and comes in as an input; the other rules need the score first and stay eager. A graph
holds the weights it was traced with: :meth:`StepGraph.current` tells whether the model's still
are those (an optimiser's step, or loaded weights, bump the parameters' version counters).

Example:
    >>> from model.network.config import tiny
    >>> from model.inference.latent_cache import PackedTables, LatentTable, direction_grid
    >>> model = ScoreModel(tiny()).eval()
    >>> grid = direction_grid(42, torch.device("cpu"))
    >>> D = model.config.encoder.latent_vectors
    >>> table = LatentTable(grid, torch.randn(42, D, 3), 3)
    >>> step = StepGraph(model, grid, 3).bind(torch.randn(2, D, 3), torch.zeros(2, 3), PackedTables.of([table], [2]))
    >>> six = torch.full((2, 6), 0.01)
    >>> R, t = step(torch.eye(3).expand(2, 3, 3), torch.tensor([[0.0, 0, 1], [0, 0, 2]]), torch.full((2,), 0.5),
    ...             six, six, six)
    >>> R.shape, t.shape
    (torch.Size([2, 3, 3]), torch.Size([2, 3]))
"""
from __future__ import annotations

import io
import logging
import time
import warnings

import torch
from torch import nn

from model.inference.latent_cache import DirectionGrid, PackedTables, packed_latents
from model.inference.sampler import StepFn, langevin_update
from model.network.score_model import ScoreModel

log = logging.getLogger(__name__)

INPUTS = ("R", "t", "z_s", "camera", "latents", "offset", "time", "alpha", "coef", "noise")
OUTPUTS = ("R_out", "t_out")


class LangevinStep(nn.Module):
    """One Langevin step with the latent looked up in packed tables, as a module to trace.
    ``R (P, 3, 3)``, ``t (P, 3)``, ``z_s (P, D, 3)`` each particle's scene latent, ``camera (P, 3)``,
    ``latents (T, D, 3)`` and ``offset (P,)`` the packed tables, ``time (P,)``, and ``alpha``,
    ``coef``, ``noise (P, 6)`` as :func:`~model.inference.sampler.langevin_update` takes them
    ``-> R, t`` moved."""

    def __init__(self, model: ScoreModel, grid: DirectionGrid, neighbours: int):
        super().__init__()
        self.model, self.grid, self.neighbours = model, grid, neighbours

    def forward(self, R, t, z_s, camera, latents, offset, time, alpha, coef, noise):
        z_o = packed_latents(latents, offset, self.grid, self.neighbours, R, t, camera)
        return langevin_update(R, t, self.model.score(z_s, z_o, R, t, time), alpha, coef, noise)


def trace_step(model: ScoreModel, grid: DirectionGrid, neighbours: int) -> bytes:
    """The ONNX graph of :class:`LangevinStep` (``model`` in float32 on the CPU), for any number
    of particles and table rows."""
    D, n = model.config.encoder.latent_vectors, 4
    six = torch.full((n, 6), 0.01)
    example = (torch.eye(3).expand(n, 3, 3).contiguous(), torch.zeros(n, 3), torch.randn(n, D, 3), torch.ones(n, 3),
               torch.randn(len(grid.directions), D, 3), torch.zeros(n, dtype=torch.long), torch.full((n,), 0.5),
               six, six, six)
    buf = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        # The tracer names every constant it folds in (the grid, the diffusion's scales): expected.
        warnings.simplefilter("ignore")
        torch.onnx.export(LangevinStep(model, grid, neighbours), example, buf, input_names=list(INPUTS),
                          output_names=list(OUTPUTS), dynamic_axes={name: {0: f"n_{name}"} for name in INPUTS + OUTPUTS},
                          opset_version=17, dynamo=False)
    return buf.getvalue()


# Batches of at most this many particles step on one thread: a lone request's 20 particles are too
# few for a second thread to pay (79 against 88 ms a request on 2 cores), 80 particles gain a
# little from it (59.8 against 61.1 ms an object); the results are the same to the bit.
SMALL_BATCH = 32


class StepGraph:
    """:class:`LangevinStep` of ``model`` and ``grid`` in ONNX Runtime sessions: one on a single
    thread for batches of at most :data:`SMALL_BATCH` particles, one on ``threads`` CPU threads
    (torch's count where ``None``) for larger ones; :meth:`bind` gives a batch's step function.
    The sessions' threads sleep between runs instead of spinning: spinning ones take the cores
    from torch's threads, which run the stages around the steps (measured: with ONNX Runtime's
    default spinning, the eager stages around it ran 1.8× slower)."""

    def __init__(self, model: ScoreModel, grid: DirectionGrid, neighbours: int, threads: int | None = None):
        if next(model.parameters()).device.type != "cpu":
            raise ValueError("StepGraph: the step graph runs on the CPU; a model on another device steps in torch")
        start = time.perf_counter()
        self.grid, self.neighbours = grid, neighbours
        self.version = weights_version(model)
        self.threads = threads or torch.get_num_threads()
        graph = trace_step(model, grid, neighbours)
        self.sessions = {n: _session(graph, n) for n in sorted({1, self.threads})}
        log.debug("step graph ready", extra={"seconds": round(time.perf_counter() - start, 2), "threads": self.threads})

    def current(self, model: ScoreModel) -> bool:
        """Whether ``model``'s weights are still those traced into the graph."""
        return weights_version(model) == self.version

    def bind(self, z_s: torch.Tensor, camera: torch.Tensor, tables: PackedTables) -> StepFn:
        """The :data:`~model.inference.sampler.StepFn` of a batch: each particle's scene latent
        ``z_s (P, D, 3)``, camera centre ``camera (P, 3)`` and tables, fixed for its steps."""
        if tables.grid is not self.grid or tables.neighbours != self.neighbours:
            raise ValueError("StepGraph: the tables were built on another direction grid or neighbour count")
        fixed = {"z_s": _array(z_s), "camera": _array(camera), "latents": _array(tables.latents),
                 "offset": _array(tables.offset)}
        session = self.sessions[1 if len(z_s) <= SMALL_BATCH else self.threads]

        def step(R, t, time, alpha, coef, noise):
            moving = {"R": R, "t": t, "time": time, "alpha": alpha, "coef": coef, "noise": noise}
            R_out, t_out = session.run(None, {**fixed, **{k: _array(v) for k, v in moving.items()}})
            return torch.from_numpy(R_out), torch.from_numpy(t_out)
        return step


def _session(graph: bytes, threads: int):
    """An ONNX Runtime session of ``graph`` on ``threads`` intra-op threads that do not spin."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.log_severity_level = 3
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(graph, options, providers=["CPUExecutionProvider"])


def weights_version(model: nn.Module) -> tuple[int, ...]:
    """The version counters of ``model``'s parameters: an optimiser's in-place update, or loading
    other weights, bumps them."""
    return tuple(p._version for p in model.parameters())


def _array(x: torch.Tensor):
    """``x`` as a C-contiguous numpy array (a view where it already is one)."""
    return x.detach().contiguous().numpy()
