"""One run directory: its layout and lock, the run record, provenance, metrics and checkpoints.
"""
