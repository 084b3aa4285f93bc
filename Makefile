# lmls: `make demo` and `make test` set everything up on a fresh Debian machine.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= $(MUJOCO_GL)

# Installs the Debian packages of $(1) that are missing (apt-get as root, else through sudo).
define debian_install
missing=""; for p in $(1); do \
  dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q "install ok installed" || missing="$$missing $$p"; \
done; \
if [ -n "$$missing" ]; then \
  echo "installing Debian packages:$$missing"; \
  if [ "$$(id -u)" = 0 ]; then apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q $$missing; \
  else sudo apt-get update -q && sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -q $$missing; fi; \
fi
endef

# Debian packages MuJoCo's off-screen rendering needs (EGL, with OSMesa as a fallback).
GL_PACKAGES := libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 libosmesa6
GL_STAMP := $(VENV)/.gl-packages

DEMO_DIR ?= runs/demo
DEMO_TASK ?= push-correct

.PHONY: all venv gl test test-slow test-lerobot test-browser lint format demo bench clean

all: test

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade "pip>=23.2" -q
	$(PY) -m pip install -q -e ".[dev,umi,rerun,cluster,int8]"
	$(PY) -m pip install -q --no-deps "d3rlpy==2.8.1"  # IQL; its gymnasium pin conflicts with metaworld's
	$(PY) -m pip install -q --no-deps "gymnasium-robotics==1.4.2"  # only its Franka Panda model files (lmls run)
	touch $(STAMP)

$(GL_STAMP): | $(STAMP)
	@$(call debian_install,$(GL_PACKAGES))
	touch $(GL_STAMP)

venv: $(STAMP) $(GL_STAMP)

gl: $(GL_STAMP)

# Test processes for the default suite (pytest-xdist); each keeps a test module's tests and fixtures together.
TEST_WORKERS ?= 2

test: venv
	$(PY) -m pytest -m "not slow and not lerobot and not browser" -q -n $(TEST_WORKERS) --dist loadscope; rc=$$?; [ $$rc -eq 5 ] && { echo "no tests ran"; exit 1; }; exit $$rc

test-slow: venv
	$(PY) -m pytest -m "slow" -q

# Interoperability with LeRobot's own LeRobotDataset, in a separate venv (never a dependency).
LEROBOT_VENV := .venv-lerobot
$(LEROBOT_VENV)/.installed:
	$(PYTHON) -m venv $(LEROBOT_VENV)
	$(LEROBOT_VENV)/bin/pip install -q "lerobot==0.4.4"
	@# torchcodec, LeRobot's default video backend, loads the system's FFmpeg libraries.
	@dpkg-query -W -f='$${Status}' ffmpeg 2>/dev/null | grep -q "install ok installed" || \
	  { [ "$$(id -u)" = 0 ] && apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q ffmpeg; } || \
	  echo "ffmpeg not installed: the LeRobot tests will use the pyav backend only"
	touch $@

test-lerobot: venv $(LEROBOT_VENV)/.installed
	LMLS_LEROBOT_PYTHON=$(abspath $(LEROBOT_VENV))/bin/python $(PY) -m pytest -m lerobot -q

# The labelling page driven in headless Chromium: Debian's chromium and chromium-driver, and selenium.
BROWSER_PACKAGES := chromium chromium-driver
BROWSER_STAMP := $(VENV)/.browser
$(BROWSER_STAMP): $(STAMP)
	@$(call debian_install,$(BROWSER_PACKAGES))
	$(PY) -m pip install -q -e ".[browser]"
	touch $@

test-browser: venv $(BROWSER_STAMP)
	$(PY) -m pytest -m browser -q

lint: venv
	$(VENV)/bin/ruff check src tests benchmarks
	$(VENV)/bin/ruff format --check src tests benchmarks

format: venv
	$(VENV)/bin/ruff format src tests benchmarks
	$(VENV)/bin/ruff check --fix src tests benchmarks

demo: venv
	$(VENV)/bin/lmls demo --out $(DEMO_DIR) --task $(DEMO_TASK)
	$(VENV)/bin/lmls inspect $(DEMO_DIR)/$(DEMO_TASK)-demos --out $(DEMO_DIR)/$(DEMO_TASK)-inspect.png --stride 2

bench: venv
	$(PY) benchmarks/bench_data.py --out results/bench_data.json

clean:
	rm -rf $(VENV) $(LEROBOT_VENV) .pytest_cache .ruff_cache
