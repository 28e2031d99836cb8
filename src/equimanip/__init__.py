"""equimanip: SE(3)/SIM(3)-equivariant robot manipulation policies, an exactly symmetric
MuJoCo benchmark, and one pipeline (collect -> train -> evaluate -> benchmark -> serve)."""

__version__ = "0.1.0"
