"""Shared test settings: hypothesis runs derandomised (the same examples every run) and without
deadlines, so the suite is deterministic on a loaded 2-core machine."""

import os

# The suite runs torch on one thread without OpenMP busy-waiting: on this 2-core machine torch's
# spinning OpenMP threads starve the Rust ops' rayon threads and nested MKL LAPACK teams (the MPC's
# torch twin) slowed single tests from seconds to many minutes. Must precede importing torch.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pytest  # noqa: E402
import torch  # noqa: E402
from hypothesis import HealthCheck, settings  # noqa: E402

settings.register_profile(
    "ci",
    derandomize=True,
    deadline=None,
    max_examples=60,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
torch.manual_seed(0)
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Every test starts on one torch thread, whatever an earlier test (the in-process demo, a
    training run) set: with 2 threads the MPC's torch twin stalls in nested MKL LAPACK teams."""
    torch.set_num_threads(1)
    yield
