"""Cohorts: manifests, the job ledger, worker queues."""
