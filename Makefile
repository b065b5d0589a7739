# bevhil: two commands do all the set-up on a fresh machine.
#   make demo   - builds .venv and runs the main job on the embedded default
#   make test   - builds .venv (and the system tools the tests use) and runs the whole suite
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test test-fast sysdeps bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	$(PY) -m pip install --quiet --no-deps 'wltp==0.1.2a0'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/bevhil demo

# System packages the test suite drives for real (installed only where missing; needs root).
sysdeps:
	@bash scripts/install-sysdeps

# Lint (ruff) and type-check (mypy, src/bevhil), both configured in pyproject.toml; host
# tests on two pytest-xdist workers (the live-loop modules one group, tests/conftest.py);
# then the vcan group in one guest (scripts/vcan-run, docs/vcan.md); then the systemd
# group: one boot of a guest with systemd as PID 1 (tests/systemd, docs/deployment.md).
# pytest exits 5 when it collects nothing: only for the vcan group is that a pass.
# Where vcan cannot be brought up at all (vcan-run exits 125 and says why), the vcan group
# is skipped with that reason on a developer's machine and fails under CI=true; the systemd
# group does the same by itself (not root, no debootstrap, the archive unreachable). Its
# guest root (debootstrap, cached) is built in the background while the vcan group runs.
test: $(STAMP) sysdeps
	$(PY) -m ruff check src tests bench examples
	$(PY) -m mypy
	$(PY) -m pytest -n 2 --dist loadgroup -m "not vcan and not systemd"
	@$(PY) -m bevhil.vcan.sdroot . > .systemd-root-prebuild.log 2>&1 & pre=$$!; \
	rc=0; scripts/vcan-run -- $(PY) -m pytest -m vcan || rc=$$?; \
	wait $$pre || echo "make test: systemd root prebuild failed (.systemd-root-prebuild.log)"; \
	if [ $$rc -eq 5 ]; then rc=0; fi; \
	if [ $$rc -eq 125 ] && [ "$${CI:-}" != "true" ]; then \
	    echo "make test: vcan group SKIPPED: vcan0 cannot be brought up here (see above)"; rc=0; fi; \
	exit $$rc
	$(PY) -m pytest -m systemd tests/systemd

bench: $(STAMP)
	for b in bench/bench_*.py; do $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) build src/*.egg-info .pytest_cache .mypy_cache
