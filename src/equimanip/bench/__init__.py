"""equimanip.bench."""
