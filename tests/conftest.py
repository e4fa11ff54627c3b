import os

import pytest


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


# The service fixtures (a tiny model, two objects, a running server) serve the server's, the
# client's and the benchmarks' tests alike.
pytest_plugins = ["service_fixtures"]
