# One entry point. `make demo` and `make test` bootstrap the venv on first use.
VENV ?= .venv
PY := $(VENV)/bin/python
SHARED ?= ../shared/data
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
# OpenMP threads that spin-wait starve each other on a 2-core machine (measured 20x slower mapping).
export OMP_WAIT_POLICY ?= PASSIVE

.PHONY: setup demo lint test test-slow sample-bag synthetic bench bench-lmo bench-synthetic bench-unpose bench-unpose-tracking bench-ablations clean

setup:
	@./scripts/bootstrap.sh

demo: setup
	$(VENV)/bin/unpose demo

# Static checks (ruff: pyproject.toml [tool.ruff]; mypy strict on the core). `make test` runs them first.
lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy unpose_core

test: setup lint
	$(PY) -m pytest -q

test-slow: setup
	$(PY) -m pytest -q -m slow

# How bags/lmo_scene2 was made (needs ../shared/data).
sample-bag: setup
	rm -rf bags/lmo_scene2
	$(VENV)/bin/unpose make-bag $(SHARED)/lmo_scene2/test/000002 bags/lmo_scene2 \
	    --objects 1 10 11 --max-frames 150 --fps 10 --images compressed --jpeg-quality 85

# How bags/lmo_scene2/models (the demo's ground-truth models, decimated) was made; rerun after sample-bag.
.PHONY: demo-models
demo-models: setup
	$(PY) scripts/make_demo_models.py $(SHARED)/lmo_scene2/models bags/lmo_scene2/models --objects 1 10 11 --triangles 7000

# How bags/ycb_table (the demo's 30 Hz stream) was made: the project's simulator (needs ../shared/data/ycbv_models).
YCB_TABLE_SCENE := out/ycb_table_scene
.PHONY: demo-bag
demo-bag: setup
	rm -rf $(YCB_TABLE_SCENE) bags/ycb_table
	$(VENV)/bin/unpose make-synthetic $(YCB_TABLE_SCENE) $(SHARED)/ycbv_models/003_cracker_box/textured.obj \
	    $(SHARED)/ycbv_models/025_mug/textured.obj $(SHARED)/ycbv_models/035_power_drill/textured.obj \
	    --together --frames 300 --seed 1 --turns 0.2 --radius 0.5 0.7 --elevation 30 55 \
	    --noise-correlation-px 2 --width 424 --height 240
	$(VENV)/bin/unpose make-bag $(YCB_TABLE_SCENE)/test/000001 bags/ycb_table --fps 30 --images compressed \
	    --jpeg-quality 85 --png-level 9
	$(PY) scripts/make_demo_models.py $(YCB_TABLE_SCENE)/models bags/ycb_table/models --objects 2 14 15 --triangles 7000

# Benchmarks (need ../shared/data). Results: out/<name>/results.{json,md}, curves.png, overlays.
METHOD ?= baseline
TEST_STRIDE ?= 1
SETTINGS ?= known estimated
YCBV := $(SHARED)/ycbv_models
SYN_OBJECTS := 003_cracker_box 004_sugar_box 025_mug 035_power_drill 021_bleach_cleanser

synthetic: setup
	rm -rf out/syn_ycbv
	$(VENV)/bin/unpose make-synthetic out/syn_ycbv $(foreach o,$(SYN_OBJECTS),$(YCBV)/$(o)/textured.obj) \
	    --occluder $(YCBV)/061_foam_brick/textured.obj --frames 60

# ESTIMATION: per-frame (default; each test frame from the model alone, the paper's/BOP's protocol) or
# tracking (frames in time order from the method's own earlier estimates). SEEDS: one run per seed.
ESTIMATION ?= per-frame
SEEDS ?= 0
VIEWS ?= 1 8 16
BENCH_FLAGS ?=
BENCH_SUFFIX = $(if $(filter tracking,$(ESTIMATION)),_tracking,)

bench-lmo: setup
	$(VENV)/bin/unpose bench --method $(METHOD) --dataset $(SHARED)/lmo_scene2 --objects 1 10 11 \
	    --views $(VIEWS) --settings $(SETTINGS) --estimation $(ESTIMATION) --seeds $(SEEDS) \
	    --test-stride $(TEST_STRIDE) $(BENCH_FLAGS) --out out/bench_lmo_$(METHOD)$(BENCH_SUFFIX)

bench-synthetic: setup
	test -d out/syn_ycbv || $(MAKE) synthetic
	$(VENV)/bin/unpose bench --method $(METHOD) --dataset out/syn_ycbv --objects 2 3 12 14 15 \
	    --views $(VIEWS) --settings $(SETTINGS) --estimation $(ESTIMATION) --seeds $(SEEDS) \
	    --test-stride $(TEST_STRIDE) $(BENCH_FLAGS) --out out/bench_syn_$(METHOD)$(BENCH_SUFFIX)

bench: bench-lmo bench-synthetic

# The headline (DESIGN.md, "Evaluation protocol"): per-frame, reference poses known and estimated,
# 3 seeds, unpose and the baseline on every 6th LM-O / 3rd synthetic test frame, then the comparison
# tables (out/compare_{lmo,syn}.md; `~` marks a difference within the seeds' spread). It runs as one
# part per (data set, method, object), JOBS at once with one thread each (scripts/bench_part.sh),
# merged into out/bench_{lmo,syn}_<method>[_tracking]: the same numbers as one `unpose bench` per data
# set, in about half the time on 2 cores.
HEADLINE_SEEDS ?= 0 1 2
JOBS ?= 2
LMO_OBJECTS := 1 10 11
SYN_IDS := 2 3 12 14 15
PARTS := out/parts
define run_headline
	test -d out/syn_ycbv || $(MAKE) synthetic
	rm -rf $(PARTS)/*_$(1)_*
	for m in unpose baseline; do for o in $(LMO_OBJECTS); do echo lmo $$m $$o; done; \
	    for o in $(SYN_IDS); do echo syn $$m $$o; done; done | \
	    VENV=$(VENV) SHARED=$(SHARED) SEEDS="$(HEADLINE_SEEDS)" ESTIMATION=$(1) PARTS=$(PARTS) \
	    xargs -P $(JOBS) -L 1 ./scripts/bench_part.sh
	for d in lmo syn; do for m in unpose baseline; do \
	    $(PY) -m unpose_core.eval.merge $(PARTS)/$${d}_$${m}_$(1)_* --out out/bench_$${d}_$${m}$(2) > /dev/null || exit 1; \
	done; $(PY) -m unpose_core.eval.compare out/bench_$${d}_unpose$(2) out/bench_$${d}_baseline$(2) \
	    --out out/compare_$${d}$(2).md; done
endef

bench-unpose: setup
	$(call run_headline,per-frame,)

# Secondary rows: the same in tracking mode.
bench-unpose-tracking: setup
	$(call run_headline,tracking,_tracking)

# The paper's ablations (known reference poses, per-frame, 3 seeds) against the full method.
bench-ablations: setup
	for m in unpose unpose-no-prior unpose-no-uncertainty unpose-no-ba; do \
	    $(MAKE) bench-lmo METHOD=$$m TEST_STRIDE=6 SETTINGS=known SEEDS="$(HEADLINE_SEEDS)" BENCH_SUFFIX=_known && \
	    $(MAKE) bench-synthetic METHOD=$$m TEST_STRIDE=3 SETTINGS=known SEEDS="$(HEADLINE_SEEDS)" BENCH_SUFFIX=_known || exit 1; done
	$(PY) -m unpose_core.eval.compare $(foreach m,unpose unpose-no-prior unpose-no-uncertainty unpose-no-ba,out/bench_lmo_$(m)_known) \
	    --out out/ablation_lmo.md
	$(PY) -m unpose_core.eval.compare $(foreach m,unpose unpose-no-prior unpose-no-uncertainty unpose-no-ba,out/bench_syn_$(m)_known) \
	    --out out/ablation_syn.md

clean:
	rm -rf build $(VENV)
