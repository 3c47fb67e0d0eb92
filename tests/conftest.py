import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

# before torch is imported anywhere: no OpenMP spin-waiting on a shared 2-core machine
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
