"""Test configuration: hypothesis runs derandomized (seeded) everywhere."""

from hypothesis import HealthCheck, settings

settings.register_profile(
    "flytrack", derandomize=True, database=None, deadline=None, max_examples=60,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("flytrack")


import shutil  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def small_recording_master(tmp_path_factory):
    """A small synthetic recording (3 cameras, 128 px, 24 frames), made once per session."""
    from flytrack.synth import SynthConfig, synthesize

    out = tmp_path_factory.mktemp("rec") / "small"
    synthesize(out, SynthConfig(fly="model", frames=24, size=128, fly_px=40.0, seed=11))
    return out


@pytest.fixture
def small_recording(small_recording_master, tmp_path):
    """A private copy of the small recording that a test may change."""
    dst = tmp_path / "rec"
    shutil.copytree(small_recording_master, dst)
    return dst
