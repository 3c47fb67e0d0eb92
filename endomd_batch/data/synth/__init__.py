"""Synthetic degraded colonoscopy sequences in the C3VDv2 layout, with ground truth beside them.

    from endomd_batch.data.synth import SynthSpec, generate_sequence
    result = generate_sequence(Path("data/demo"), SynthSpec(name="synth_000", seed=0))
"""

from endomd_batch.data.synth.generate import SynthResult, camera_for, generate_sequence
from endomd_batch.data.synth.spec import SynthSpec

__all__ = ["SynthResult", "SynthSpec", "camera_for", "generate_sequence"]
