# vrmi: `make demo` and `make test` each set up a fresh machine first.
SHELL := /bin/bash
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
# blender and python3-numpy: the GLB import test (Debian's Blender runs on the system Python).
# postgresql: the clinic's database tests start a throwaway cluster; nats-server: the broker
# between server instances; ffmpeg: the patient page's recordings; poppler-utils: PDF pages as images.
APT_PACKAGES := python3.11-venv libusb-1.0-0 chromium chromium-driver blender python3-numpy \
  postgresql nats-server ffmpeg poppler-utils
export GLOG_minloglevel := 2
export TF_CPP_MIN_LOG_LEVEL := 2

.PHONY: setup system check demo test bench clean

setup: system $(VENV)/.installed node_modules/.installed

# System packages: Open3D needs libusb; the browser tests need Chromium.
system:
	@missing=""; for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing system packages:$$missing"; \
	  SUDO=$$([ "$$(id -u)" = 0 ] || echo sudo); \
	  $$SUDO apt-get update -q && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -q $$missing; \
	fi

$(VENV)/.installed: pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -c constraints.txt torch==2.13.0
	$(PY) -m pip install -q -c constraints.txt -e '.[test]'
	touch $@

node_modules/.installed: package.json package-lock.json
	npm ci --no-audit --no-fund
	touch $@

demo: setup
	$(PY) -m vrmi.demo out/demo

# The code's own checks: lint and import order, types, the layering contracts.
check: setup
	$(VENV)/bin/ruff check src tests bench
	$(VENV)/bin/mypy
	$(VENV)/bin/lint-imports
	npx eslint src/vrmi/web tests/js

test: setup check
	$(PY) -m pytest -q

# bench/live.py's loss/delay fallback (no sch_netem): iptables (statistic, NFQUEUE) and ping.
bench: setup
	@$(MAKE) --no-print-directory system APT_PACKAGES="iptables iputils-ping"
	$(PY) bench/run_all.py

clean:
	rm -rf out
