# One entry point. `make demo` and `make test` bootstrap the venv on first use.
VENV ?= .venv
PY := $(VENV)/bin/python
SHARED ?= ../shared/data
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST

.PHONY: setup demo test test-slow sample-bag clean

setup:
	@./scripts/bootstrap.sh

demo: setup
	$(VENV)/bin/unpose demo

test: setup
	$(PY) -m pytest -q

test-slow: setup
	$(PY) -m pytest -q -m slow

# How bags/lmo_scene2 was made (needs ../shared/data).
sample-bag: setup
	rm -rf bags/lmo_scene2
	$(VENV)/bin/unpose make-bag $(SHARED)/lmo_scene2/test/000002 bags/lmo_scene2 \
	    --objects 1 10 11 --max-frames 150 --fps 10 --images compressed --jpeg-quality 85

clean:
	rm -rf build $(VENV)
