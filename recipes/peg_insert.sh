#!/bin/sh
# The README's peg_insert row for dp3 / EquiBot / E3Flow: EquiBot and dp3 (make repro-equibot,
# which trains its pick_place EquiBot too), then E3Flow with its default settings (SDP beside it).
set -eu
cd "$(dirname "$0")/.."
make repro-equibot HARD_TASK=peg_insert
exec make repro-e3flow E3FLOW_TASK=peg_insert
