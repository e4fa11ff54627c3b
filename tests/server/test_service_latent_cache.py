"""The server's latent-cache mode: tables for every object before SERVING, kept on disk."""
from __future__ import annotations

import pytest

from client import InferenceParams, PoseClient
from server.settings import ConfigError, ServerConfig
from service_helpers import frame_of, render


def test_latent_cache_server_builds_tables_at_start_and_reuses_them(make_server, tmp_path):
    server = make_server(latent_cache=True, latent_cache_directions=24, latent_cache_dir=str(tmp_path))
    assert len(list(tmp_path.glob("*.safetensors"))) == len(server.objects)  # built during warm-up
    with PoseClient(f"127.0.0.1:{server.port}", timeout=30) as client:
        result = client.estimate(frame_of(render(server), params=InferenceParams(particles=5, steps=6, seed=2)))
    (obj,) = result.objects
    assert obj.ok and len(obj.hypotheses) == 5
    server.stop(grace=0)

    again = make_server(start=False, latent_cache=True, latent_cache_directions=24, latent_cache_dir=str(tmp_path))
    clouds = []
    again.estimator.model.encoder.register_forward_hook(lambda m, args, out: clouds.append(args[0].shape[0]))
    again.start()
    assert again.ready.wait(30)
    # The warm-up's two searches only (the second timed for the frame budget): both tables came from disk.
    assert sum(clouds) == 2
    with PoseClient(f"127.0.0.1:{again.port}", timeout=30) as client:
        repeat = client.estimate(frame_of(render(again), params=InferenceParams(particles=5, steps=6, seed=2)))
    # Tables loaded from disk give the same answer as freshly built ones.
    assert [h.t.tolist() for h in repeat.objects[0].hypotheses] == [h.t.tolist() for h in obj.hypotheses]


def test_too_few_cache_directions_stop_the_config_naming_the_setting():
    with pytest.raises(ConfigError, match="latent_cache_directions must be ≥ 4, got 3"):
        ServerConfig(latent_cache=True, latent_cache_directions=3)


def test_an_unwritable_cache_dir_fails_the_warm_up_and_the_server_never_serves(make_server, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    server = make_server(start=False, latent_cache=True, latent_cache_directions=8,
                         latent_cache_dir=str(blocker / "latents"))
    server.start()
    assert server.shutdown_requested.wait(30)
    assert not server.ready.is_set()
    assert isinstance(server.warmup_error, OSError) and "a-file" in str(server.warmup_error)
