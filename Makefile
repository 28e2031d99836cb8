# equimanip: `make demo` runs the main job, `make test` runs the tests. Both set up .venv first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
EQ := $(BIN)/equimanip

export MUJOCO_GL ?= egl
export HF_HUB_OFFLINE := 1

# Long measurements (not tests). Their outputs land in runs/ (git-ignored).
RUNS := runs
MINUTES_BASELINE ?= 20
MINUTES_EQUIBOT ?= 30
EPISODES ?= 100
# every repro evaluation: canonical, the exact settings (gravity turns with the scene) and tilt
# (the workspace tilted up to 15° under the world's gravity: docs/benchmark.md)
EVAL_SETTINGS ?= canonical,se3,sim3,tilt
HARD_TASK ?= open_drawer
# the CPU training recipe every repro run uses (README "Measured"); the learning rate per
# policy (EquiBot's vector-neuron U-Net trains best at 1e-3, dp3's at 3e-4). EquiBot trains
# through torch.compile: its first step compiles (5.5-8.5 min of the 30 with an empty inductor
# cache, ~40 s with a warm one), the steps after it run 1.1-1.6x faster (docs/experiments/equibot.md)
RECIPE := --preset cpu --batch-size 32 --warmup 200 --no-progress
DP3_FLAGS := --lr 3e-4
EQUIBOT_FLAGS := --lr 1e-3 --compile

.PHONY: install test demo lint bench repro repro-envs repro-baselines repro-equibot repro-e3flow repro-dp repro-equact repro-dda3d repro-tilt gpu-check

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	# pinned CPU build from the local disk; pyproject says torch>=2.3 so GPU users bring their own
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[dev,video]'
	# the viewer's browser test opens the page in Chromium (Debian's package); where it cannot be
	# installed (no root, no apt) that one test is skipped and says why
	command -v chromium >/dev/null || { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null && \
	  { apt-get install -y -q chromium >/dev/null 2>&1 || \
	    { apt-get update -q >/dev/null 2>&1 && apt-get install -y -q chromium >/dev/null 2>&1; }; }; } || \
	  echo "chromium not installed: tests/view's browser test will be skipped"
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -p no:cacheprovider -n 2 tests

# the equivariance table of every layer, then collect -> train dp3 and EquiBot side by side (a
# fixed number of steps each) -> evaluate in canonical and se3 -> table and GIFs (about 15 min)
demo: $(STAMP)
	$(EQ) check
	$(EQ) demo

lint: $(STAMP)
	$(BIN)/ruff check src tests
	$(BIN)/ruff format --check src tests

bench: $(STAMP)
	$(EQ) bench ops --threads 1
	$(EQ) bench env

repro: repro-envs repro-baselines repro-equibot repro-e3flow repro-dp repro-equact repro-dda3d

# symmetry of every task (10 random g per setting) and expert success over 100 seeds; then the
# tilt setting's expert success and at-rest motion against the tilt angle (docs/benchmark.md)
repro-envs: $(STAMP)
	$(BIN)/python -m equimanip.commands.verify
	$(BIN)/python -m equimanip.commands.verify tilt --seeds 100 --degrees 0,10,15,20,25,30,45

# 256-point clouds cropped above the table (objects, fixtures, gripper), as in the EquiBot / DP3
# papers; rebuilt when the tasks change (a store from older task definitions is stale)
$(RUNS)/%_10.zarr: $(STAMP) src/equimanip/envs/tasks.py src/equimanip/envs/base.py src/equimanip/data/collect.py
	rm -rf $@
	$(EQ) collect --task $* --setting canonical --episodes 10 --no-table-points --n-points 256 \
	  --out $@

# dp3 on 10 canonical demos, evaluated in canonical / se3 / sim3
repro-baselines: $(RUNS)/pick_place_10.zarr
	$(EQ) train --policy dp3 $(RECIPE) $(DP3_FLAGS) --data $< --out $(RUNS)/dp3_pick_place \
	  --minutes $(MINUTES_BASELINE)
	$(EQ) eval --run $(RUNS)/dp3_pick_place --settings $(EVAL_SETTINGS) \
	  --episodes $(EPISODES) --workers 2 --no-progress

repro-equibot: $(RUNS)/pick_place_10.zarr $(RUNS)/$(HARD_TASK)_10.zarr
	for task in pick_place $(HARD_TASK); do \
	  $(EQ) train --policy equibot $(RECIPE) $(EQUIBOT_FLAGS) --data $(RUNS)/$${task}_10.zarr \
	    --out $(RUNS)/equibot_$$task --minutes $(MINUTES_EQUIBOT) && \
	  $(EQ) eval --run $(RUNS)/equibot_$$task --settings $(EVAL_SETTINGS) \
	    --episodes $(EPISODES) --workers 2 --no-progress || exit 1; \
	done
	# dp3 beside it on the harder task, for as long (pick_place's dp3 is repro-baselines)
	$(EQ) train --policy dp3 $(RECIPE) $(DP3_FLAGS) --data $(RUNS)/$(HARD_TASK)_10.zarr \
	  --out $(RUNS)/dp3_$(HARD_TASK) --minutes $(MINUTES_EQUIBOT)
	$(EQ) eval --run $(RUNS)/dp3_$(HARD_TASK) --settings $(EVAL_SETTINGS) \
	  --episodes $(EPISODES) --workers 2 --no-progress

# E3Flow (wrist camera + points, rectified flow, Euler 10) and SDP (same network, no images;
# trained as DDPM, sampled by DDPM in 10 strided steps: what the README's SDP rows ran) side by side, one core each, on stores with the wrist
# camera; batch 16 (twice the steps of batch 32 in the same minutes: 1,987 steps scored 85% where
# 997 at batch 32 scored 15%, docs/experiments/e3flow.md); evaluated in canonical / se3 / sim3
MINUTES_E3FLOW ?= 30
E3FLOW_EPISODES ?= 100
E3FLOW_TASK ?= pick_place
E3FLOW_RECIPE := --preset cpu --batch-size 16 --warmup 200 --lr 1e-3 --no-progress
# extra E3Flow flags, e.g. E3FLOW_FLAGS='--set noise_draws=2 image.rotation_deg=180' (the
# README's pick_place rows; add '--seed 1' for another training seed) or
# E3FLOW_FLAGS='--set gripper_axes=approach image.rotation_deg=180' (its open_drawer and
# slope_store rows: blind to the gripper's roll, the wrist image turned in training)
E3FLOW_FLAGS ?=
# extra SDP flags, e.g. SDP_FLAGS='--set gripper_axes=approach' (the README's second SDP open_drawer row)
SDP_FLAGS ?=
$(RUNS)/%_10_wrist.zarr: $(STAMP) src/equimanip/envs/tasks.py src/equimanip/envs/base.py src/equimanip/data/collect.py
	rm -rf $@
	$(EQ) collect --task $* --setting canonical --episodes 10 --no-table-points --n-points 256 \
	  --wrist-rgb --out $@

repro-e3flow: $(RUNS)/$(E3FLOW_TASK)_10_wrist.zarr
	OMP_NUM_THREADS=1 $(EQ) train --policy e3flow $(E3FLOW_RECIPE) $(E3FLOW_FLAGS) --data $< \
	  --out $(RUNS)/e3flow_$(E3FLOW_TASK) --minutes $(MINUTES_E3FLOW) & \
	OMP_NUM_THREADS=1 $(EQ) train --policy sdp $(E3FLOW_RECIPE) $(SDP_FLAGS) --data $< \
	  --set scheduler.num_inference_steps=10 \
	  --out $(RUNS)/sdp_$(E3FLOW_TASK) --minutes $(MINUTES_E3FLOW) & wait
	for p in e3flow sdp; do \
	  $(EQ) eval --run $(RUNS)/$${p}_$(E3FLOW_TASK) --settings $(EVAL_SETTINGS) \
	    --episodes $(E3FLOW_EPISODES) --workers 2 --no-progress || exit 1; \
	done

# Diffusion Policy (dp) as its paper runs it on a robot: the wrist camera (a ResNet-18 with
# GroupNorm, trained from scratch) and the gripper state, no point cloud; trained as DDPM,
# sampled by DDIM 10 (as SDP above); the same store, batch and minutes as E3Flow
DP_TASK ?= pick_place
repro-dp: $(RUNS)/$(DP_TASK)_10_wrist.zarr
	OMP_NUM_THREADS=1 $(EQ) train --policy dp --preset cpu --batch-size 16 --warmup 200 --lr 3e-4 \
	  --no-progress --data $< --set 'obs_keys=["agent_pos","wrist_rgb"]' \
	  --set scheduler.kind='"ddim"' --set scheduler.num_inference_steps=10 \
	  --out $(RUNS)/dp_$(DP_TASK) --minutes $(MINUTES_E3FLOW)
	$(EQ) eval --run $(RUNS)/dp_$(DP_TASK) --settings $(EVAL_SETTINGS) \
	  --episodes $(E3FLOW_EPISODES) --workers 2 --no-progress

# EquAct: one model for all six tasks (10 canonical demonstrations each, point colours: the tasks
# name their targets by colour; no data/state, whose width differs between tasks; clouds cropped
# above the table, as EquiBot's and E3Flow's stores: the table's points were 84-97% of the
# 1024), MiniLM instruction features (the optional `language` extra), 60 minutes, 50 episodes
# per task and setting. EQUACT_STORE=multi6_10_rgb: the clouds with the table (the older rows)
MINUTES_EQUACT ?= 60
EQUACT_EPISODES ?= 50
# EquAct flags (default: two colour queries, what the README's rows ran) and the run's folder
# under runs/, e.g. EQUACT_STORE=multi6_10_rgb EQUACT_RUN=equact_colour (the README's last row)
EQUACT_FLAGS ?= --set colour_queries=2
EQUACT_RUN ?= equact_multi6
EQUACT_STORE ?= multi6_10_rgb_above
ALL_TASKS := pick_place stack_blocks peg_insert press_button open_drawer slope_store
$(RUNS)/multi6_10_rgb_above.zarr $(RUNS)/multi6_10_rgb.zarr: $(STAMP) src/equimanip/envs/tasks.py src/equimanip/envs/base.py src/equimanip/data/collect.py
	rm -rf $@
	for task in $(ALL_TASKS); do \
	  $(EQ) collect --task $$task --episodes 10 --point-rgb --no-wrist-rgb --no-state --append \
	    $(if $(findstring _above,$@),--no-table-points) --no-progress --out $@ || exit 1; \
	done

repro-equact: $(RUNS)/$(EQUACT_STORE).zarr
	$(BIN)/pip install --quiet -e '.[language]'
	OMP_NUM_THREADS=1 $(EQ) train --policy equact --preset cpu --batch-size 8 --lr 5e-4 --warmup 200 \
	  $(EQUACT_FLAGS) --no-progress --data $< --out $(RUNS)/$(EQUACT_RUN) --minutes $(MINUTES_EQUACT)
	for task in $(ALL_TASKS); do \
	  $(EQ) eval --run $(RUNS)/$(EQUACT_RUN) --task $$task --settings $(EVAL_SETTINGS) \
	    --episodes $(EQUACT_EPISODES) --workers 2 --no-progress || exit 1; \
	done

# On a machine with a CUDA GPU: every family's paper-size network trained 300 steps at batch 8,
# steps/s, peak memory and predict_action latency at b = 1 (docs/performance.md; a few minutes)
gpu-check: $(STAMP)
	$(BIN)/pip install --quiet -e '.[language]'
	$(EQ) bench device --device cuda --preset paper --steps 300 --batch-size 8

# DDA3D, the non-equivariant keyframe baseline (docs/dda3d.md), on EquAct's store and budget
# (the same batch, learning rate and warm-up), evaluated as EquAct is
DDA3D_RUN ?= dda3d_multi6
repro-dda3d: $(RUNS)/$(EQUACT_STORE).zarr
	$(BIN)/pip install --quiet -e '.[language]'
	OMP_NUM_THREADS=1 $(EQ) train --policy dda3d --preset cpu --batch-size 8 --lr 5e-4 --warmup 200 \
	  --no-progress --data $< --out $(RUNS)/$(DDA3D_RUN) --minutes $(MINUTES_EQUACT)
	for task in $(ALL_TASKS); do \
	  $(EQ) eval --run $(RUNS)/$(DDA3D_RUN) --task $$task --settings $(EVAL_SETTINGS) \
	    --episodes $(EQUACT_EPISODES) --workers 2 --no-progress || exit 1; \
	done

# The tilt setting on pick_place (docs/results.md, 2026-12-22): E3Flow with and without the
# gravity input and dp3, the same step budgets as their README rows (4,459 / 6,501 steps, so a
# loaded machine trains the same); E3Flow with gravity evaluated twice in tilt, reading the
# world's gravity and the workspace's down axis (--gravity-obs workspace); then the curve of
# success against the tilt angle with the expert's ceiling (docs/tilt_pick_place.png)
TILT_EPISODES ?= 100
CURVE_EPISODES ?= 50
CURVE_SETTINGS := tilt:0,tilt:10,tilt:20,tilt:30,tilt:45
E3FLOW_PP := --set noise_draws=2 image.rotation_deg=180
repro-tilt: $(RUNS)/pick_place_10_wrist.zarr $(RUNS)/pick_place_10.zarr
	OMP_NUM_THREADS=1 $(EQ) train --policy e3flow $(E3FLOW_RECIPE) $(E3FLOW_PP) --steps 4459 \
	  --data $(RUNS)/pick_place_10_wrist.zarr --out $(RUNS)/e3flow_pick_place & \
	OMP_NUM_THREADS=1 $(EQ) train --policy e3flow $(E3FLOW_RECIPE) $(E3FLOW_PP) --steps 4459 \
	  --set 'obs_keys=["point_cloud","agent_pos","wrist_rgb"]' \
	  --data $(RUNS)/pick_place_10_wrist.zarr --out $(RUNS)/e3flow_pick_place_nograv & \
	OMP_NUM_THREADS=1 $(EQ) train --policy dp3 $(RECIPE) $(DP3_FLAGS) --steps 6501 \
	  --data $(RUNS)/pick_place_10.zarr --out $(RUNS)/dp3_pick_place & wait
	for r in e3flow_pick_place e3flow_pick_place_nograv dp3_pick_place; do \
	  $(EQ) eval --run $(RUNS)/$$r --settings $(EVAL_SETTINGS) --episodes $(TILT_EPISODES) \
	    --workers 2 --no-progress || exit 1; \
	  $(EQ) eval --run $(RUNS)/$$r --settings $(CURVE_SETTINGS) --episodes $(CURVE_EPISODES) \
	    --workers 2 --no-progress --out $(RUNS)/$$r/curve || exit 1; \
	done
	$(EQ) eval --run $(RUNS)/e3flow_pick_place --settings tilt --episodes $(TILT_EPISODES) \
	  --workers 2 --no-progress --gravity-obs workspace --out $(RUNS)/e3flow_pick_place/eval_workspace
	$(EQ) eval --run $(RUNS)/e3flow_pick_place --settings $(CURVE_SETTINGS) --gravity-obs workspace \
	  --episodes $(CURVE_EPISODES) --workers 2 --no-progress --out $(RUNS)/e3flow_pick_place/curve_workspace
	$(EQ) plot --expert --out docs/tilt_pick_place.png \
	  --results "E3Flow, world gravity=$(RUNS)/e3flow_pick_place/curve/results.json" \
	  "E3Flow, workspace axis=$(RUNS)/e3flow_pick_place/curve_workspace/results.json" \
	  "E3Flow, no gravity=$(RUNS)/e3flow_pick_place_nograv/curve/results.json" \
	  "dp3=$(RUNS)/dp3_pick_place/curve/results.json"
