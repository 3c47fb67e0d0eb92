import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

# before torch is imported anywhere: no OpenMP spin-waiting on a shared 2-core machine
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


@pytest.fixture
def one_torch_thread():
    """Tiny scenes: one intra-op thread (faster, and immune to OpenMP oversubscription when the
    machine is shared)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
