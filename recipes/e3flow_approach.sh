#!/bin/sh
# E3Flow blind to the gripper's roll, its wrist image turned at random in training (SDP beside
# it, one core each, as the measured runs): the README's open_drawer and slope_store E3Flow rows.
# usage: recipes/e3flow_approach.sh TASK   (open_drawer | slope_store)
set -eu
cd "$(dirname "$0")/.."
exec make repro-e3flow E3FLOW_TASK="${1:?usage: $0 TASK}" \
  E3FLOW_FLAGS='--set gripper_axes=approach image.rotation_deg=180'
