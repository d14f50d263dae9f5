# Two-command quick start: `make run` and `make test` set up .venv when needed.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
REF_STAMP := $(VENV)/.installed-reference
PEERS_STAMP := $(VENV)/.installed-peers
RAY_STAMP := $(VENV)/.installed-ray
WANDB_STAMP := $(VENV)/.installed-wandb
DOCS_STAMP := $(VENV)/.installed-docs
FSRL_VENV := .venv-fsrl
FSRL_STAMP := $(FSRL_VENV)/.installed
# Compiled XLA programs are cached across runs and test sessions (see docs/speed.md).
export JAX_COMPILATION_CACHE_DIR ?= $(CURDIR)/.jax_cache

.PHONY: setup ray wandb docs run test test-slow bench peers peers-fsrl reference record-reference clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found (set PYTHON=/path/to/python3.11)"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test,gym,video]'
	touch $(STAMP)

# The main job: a short safe-HIRO demonstration on ball_run (the paper's method; the first
# call also trains and caches the task's cost model). The full experiment:
# python -m experiments.run env=car_run algo=safe_hiro
run: $(STAMP)
	$(PY) -m experiments.run env=ball_run algo=safe_hiro steps=20000

test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile --durations=20

# The slow checks include the sweep on a local Ray cluster, so they install the ray extra.
test-slow: $(RAY_STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile -m slow

# Ray 2.60.0 for `experiments.sweep backend=ray` (optional; backend=local needs none).
ray: $(RAY_STAMP)

$(RAY_STAMP): $(STAMP)
	$(PY) -m pip install -q -e '.[test,gym,video,ray]'
	touch $(RAY_STAMP)

# wandb 0.31.0 for `experiments.run wandb=true` (optional; TensorBoard needs none).
wandb: $(WANDB_STAMP)

$(WANDB_STAMP): $(STAMP)
	$(PY) -m pip install -q -e '.[test,gym,video,wandb]'
	touch $(WANDB_STAMP)

# The docs site into site/ (MkDocs, Material, mkdocstrings: the docs extra); warnings are errors.
docs: $(DOCS_STAMP)
	$(VENV)/bin/mkdocs build --strict --site-dir site

$(DOCS_STAMP): $(STAMP)
	$(PY) -m pip install -q -e '.[test,gym,video,docs]'
	touch $(DOCS_STAMP)

# The real pybullet benchmark, only for recording reference data and measuring peers.
# bullet-safety-gym 1.4.0 without its deps: it pins gymnasium~=0.28.1 but runs under the
# gymnasium 1.4 that the gym extra keeps (`pip check` names that pin; nothing else does).
reference: $(REF_STAMP)

$(REF_STAMP): $(STAMP)
	$(PY) -m pip install -q -e '.[test,gym,video,reference]'
	$(PY) -m pip install -q --no-deps bullet-safety-gym==1.4.0
	touch $(REF_STAMP)

# Both benchmark versions: 1.4.0 into tests/data/, the installed package at the original's
# settings into tests/data/original/ (`versions=original` records one; tests/data/README.md).
record-reference: $(REF_STAMP)
	$(PY) -m experiments.record_reference

# The peers of the trainer benchmark (SB3 TD3, sb3-contrib TRPO). torch==2.13.0 first: that
# pin is a CPU build here; a torch that SB3 pulls in unpinned is a CUDA build of several GB.
peers: $(PEERS_STAMP)

$(PEERS_STAMP): $(REF_STAMP)
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[test,gym,video,reference,peers]'
	touch $(PEERS_STAMP)

# FSRL (TRPO-Lagrangian, PPO-Lagrangian, CPO: the peers of ours) in an environment of its
# own: it needs numpy 1.x, tianshou 0.5 and wandb 0.14, which clash with the core install.
# Its pins beyond FSRL's: setuptools < 81 and sentry-sdk < 2 (wandb 0.14 imports
# pkg_resources and sentry_sdk.Hub); bullet-safety-gym 1.4.0 without deps as for `reference`.
peers-fsrl: $(FSRL_STAMP)

$(FSRL_STAMP):
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found (set PYTHON=/path/to/python3.11)"; exit 1; }
	test -x $(FSRL_VENV)/bin/python || $(PYTHON) -m venv $(FSRL_VENV)
	$(FSRL_VENV)/bin/python -m pip install -q --upgrade pip
	$(FSRL_VENV)/bin/python -m pip install -q torch==2.13.0 fast-safe-rl==0.1.0 \
		tianshou==0.5.1 numpy==1.26.4 'setuptools>=77.0.3,<81' 'sentry-sdk<2' gymnasium==1.4.0 pybullet==3.2.7
	$(FSRL_VENV)/bin/python -m pip install -q --no-deps bullet-safety-gym==1.4.0
	touch $(FSRL_STAMP)

bench: $(PEERS_STAMP) $(FSRL_STAMP)
	$(PY) -m experiments.bench all

clean:
	rm -rf $(VENV) $(FSRL_VENV) .jax_cache *.egg-info site
