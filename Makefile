# Two entry points (README): `make demo` and `make test`. Both create .venv on first use.
PYTHON ?= python3
VENV ?= .venv
# torch==2.13.0: on this project's machines pip finds the CPU build on local disk; from the public
# index it is the CUDA build (several GB). CPU-only elsewhere:
#   make setup TORCH_SPEC="torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu"
TORCH_SPEC ?= torch==2.13.0
PY := $(VENV)/bin/python
export MUJOCO_GL ?= egl

.PHONY: setup demo test gpu-check notebook clean-demo lock

# Every other dependency from the lock file (pinned, `make lock` refreshes it), then the package
# itself without resolving anything again.
$(VENV)/.installed: pyproject.toml requirements.lock
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet $$(grep '^pip==' requirements.lock)
	$(PY) -m pip install --quiet $(TORCH_SPEC)
	$(PY) -m pip install --quiet -r requirements.lock
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $@

# A fresh lock: pyproject.toml's ranges resolved in a new venv (newest releases), frozen.
lock:
	rm -rf .lock-venv
	$(PYTHON) -m venv .lock-venv
	.lock-venv/bin/python -m pip install --quiet --upgrade pip
	.lock-venv/bin/python -m pip install --quiet $(TORCH_SPEC)
	.lock-venv/bin/python -m pip install --quiet ".[dev]"
	(sed -n '1,/^$$/p' requirements.lock; .lock-venv/bin/python -m pip freeze --all \
	  --exclude-editable --exclude torch --exclude arm_idp) > requirements.lock.new
	mv requirements.lock.new requirements.lock
	rm -rf .lock-venv

setup: $(VENV)/.installed

# Main job on small embedded defaults: generate -> train -> replay (a video at the end). train's
# defaults are the fixed-point recipe (ID-ConvGPPN, --schedule fixed-point), cut to 6 epochs on
# 1,600 scenes; evaluate shows its plans at K and 2K. The video is test scene 1, the first the
# demo's planner solves (scene 0 is one of its 4.5 % failures from the stored start).
demo: setup
	$(PY) -m arm_idp.gen --bins 18 --train 1600 --val 200 --test 200 --seed 0 --out data/demo.h5 --force
	$(PY) -m arm_idp.train --data data/demo.h5 --epochs 6 --out runs/demo --force
	$(PY) -m arm_idp.evaluate --run runs/demo --k 120 240
	$(PY) -m arm_idp.replay --data data/demo.h5 --split test --index 1 --bins 18 --run runs/demo --out videos/demo.mp4 --force

# One pytest worker per core (files kept whole, so module fixtures are built once per worker).
TEST_JOBS ?= 2
test: setup
	$(PY) -m pytest -q -n $(TEST_JOBS) --dist loadfile

# Re-execute the walkthrough in place, so the committed notebook shows its figures (about 2 min).
notebook: setup
	$(PY) -c "import nbformat; from nbclient import NotebookClient; \
	p = 'notebooks/walkthrough.ipynb'; nb = nbformat.read(p, as_version=4); \
	NotebookClient(nb, timeout=600, kernel_name='python3').execute(); nbformat.write(nb, p)"

# On a CUDA machine (make setup TORCH_SPEC="torch==2.13.0 --index-url ..."): every planner one
# epoch on CUDA, a CUDA resume, evaluate + MuJoCo, torchrun with nccl; skips in one line without.
gpu-check: setup
	$(PY) -m pytest -q -m gpu -rs tests/test_gpu.py
