"""Verification studies and the reproducibility report generator (writes into docs/)."""
