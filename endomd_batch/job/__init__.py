"""One job on one sequence: its spec and result, the five stages, the SLAM run with its
checkpoints, and the records of the files each stage wrote. Knows nothing of cohorts, ledgers or
workers (`endomd_batch.batch`)."""
