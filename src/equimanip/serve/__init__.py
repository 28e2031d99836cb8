"""equimanip.serve."""
