"""Coverage: which share of the colon wall the recording saw, and where its blind spots are
(README "Coverage"). A tube model of the passed wall over the trajectory's centreline, unrolled
to an (arc length, clock angle) grid; a cell is observed when a reliable frame's primary ray hit
the reconstructed surface inside it."""
