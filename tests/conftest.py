import os

import pytest

from particlepose.commands import main as cli


@pytest.fixture(scope="session", autouse=True)
def latent_cache_dir(tmp_path_factory):
    """Latent tables that tests (and the servers they start as subprocesses) build go to a
    temporary folder, never to the user's cache."""
    folder = tmp_path_factory.mktemp("latent_cache")
    previous = os.environ.get("PARTICLEPOSE_CACHE_DIR")
    os.environ["PARTICLEPOSE_CACHE_DIR"] = str(folder)
    yield folder
    if previous is None:
        os.environ.pop("PARTICLEPOSE_CACHE_DIR", None)
    else:
        os.environ["PARTICLEPOSE_CACHE_DIR"] = previous


@pytest.fixture(scope="session")
def dataset(tmp_path_factory):
    """A tiny BOP dataset written by make-dataset: objects 1 and 6, 2 images each per split."""
    out = tmp_path_factory.mktemp("bop")
    # A quarter-resolution Linemod camera keeps rendering cheap.
    camera = ["--fx", "143.1", "--fy", "143.4", "--cx", "81.3", "--cy", "60.5", "--width", "160", "--height", "120"]
    for split, seed in (("train", 1), ("test", 2)):
        assert cli(["make-dataset", "--out", str(out), "--split", split, "--images-per-object", "2", "--seed",
                    str(seed), "--obj-ids", "1", "6", "--clutter", "0", *camera]) == 0
    return out


# The service fixtures (a tiny model, two objects, a running server) serve the server's, the
# client's and the benchmarks' tests alike.
pytest_plugins = ["service_fixtures"]
