# btfkit: `make demo` and `make test` each do all set-up from a fresh clone.

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
DEMO_OUT ?= demo-out

# Debian packages: headless GL (Mesa llvmpipe over EGL), libusb for pyusb,
# gphoto2 as a real PTP/IP peer, xvfb for the window smoke test, chromium
# to open the HTML reports in a real browser.
APT_PACKAGES := libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri libusb-1.0-0 gphoto2 xvfb chromium

.PHONY: all setup system-deps demo test test-fast typecheck clean

all: test

system-deps:
	@missing=""; for p in $(APT_PACKAGES); do \
	  dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q "install ok installed" || missing="$$missing $$p"; \
	done; \
	if [ -z "$$missing" ]; then exit 0; fi; \
	if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  echo "installing Debian packages:$$missing"; \
	  DEBIAN_FRONTEND=noninteractive apt-get update -qq && \
	  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing >/dev/null; \
	else \
	  echo "btfkit needs these Debian packages; install them as root:"; \
	  echo "  apt-get install$$missing"; exit 1; \
	fi

$(STAMP): pyproject.toml constraints.txt
	@$(PYTHON) -c 'import sys; assert sys.version_info[:2] == (3, 11), "btfkit needs Python 3.11, found " + sys.version.split()[0]'
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e '.[test]'
	@touch $@

setup: system-deps $(STAMP)

demo: setup
	$(VENV)/bin/btfkit demo --out $(DEMO_OUT)

test: setup
	$(PY) -m pytest -n 2 --dist loadfile -q

test-fast: setup
	$(PY) -m pytest -n 2 --dist loadfile -q -m "not slow"

# mypy on the foundation packages (the files and options: pyproject.toml, [tool.mypy]); the test suite runs
# it too (tests/design/test_typecheck.py)
typecheck: setup
	$(PY) -m mypy

clean:
	rm -rf $(VENV) $(DEMO_OUT) .pytest_cache .mypy_cache
