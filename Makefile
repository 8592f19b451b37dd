# Two entry points for a fresh machine: `make demo` and `make test`.
# Both create .venv when missing, install torch first (the CPU wheel pinned here;
# pyproject asks only for a range), then the package with its dev extras at the
# versions of constraints.txt (the last set the suite passed on), and the Debian
# packages the project needs when they are missing.

VENV    := .venv
PY      := $(VENV)/bin/python
PIP     := $(VENV)/bin/pip
TORCH   := torch==2.13.0
APT_PKGS := libusb-1.0-0 libegl1 libgl1 libosmesa6 chromium
STAMP   := $(VENV)/.installed

.PHONY: demo test venv apt clean

demo: $(STAMP)
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(VENV)/bin/kdil-studio demo
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(VENV)/bin/kdil-studio serve demo

test: $(STAMP)
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(PY) -m pytest

venv: $(STAMP)

$(STAMP): pyproject.toml Makefile constraints.txt
	@$(MAKE) --no-print-directory apt
	test -x $(PY) || python3 -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) show torch >/dev/null 2>&1 || $(PIP) install -q $(TORCH) -c constraints.txt
	$(PIP) install -q -e '.[dev]' -c constraints.txt
	touch $(STAMP)

apt:
	@missing=""; for p in $(APT_PKGS); do \
	  dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  SUDO=""; [ "$$(id -u)" = 0 ] || SUDO=sudo; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi

clean:
	rm -rf $(VENV) *.egg-info
