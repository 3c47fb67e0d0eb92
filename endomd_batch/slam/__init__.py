"""The online SLAM: tracking, reliability gate, keyframe memory, mapping, the per-frame loop."""
