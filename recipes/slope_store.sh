#!/bin/sh
# The README's slope_store row for dp3 / EquiBot / E3Flow: EquiBot and dp3 (make repro-equibot,
# which trains its pick_place EquiBot too), then E3Flow blind to the roll with its wrist image
# turned (SDP beside it).
set -eu
cd "$(dirname "$0")/.."
make repro-equibot HARD_TASK=slope_store
exec recipes/e3flow_approach.sh slope_store
