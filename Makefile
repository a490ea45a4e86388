# The two set-up commands of the README: `make demo` and `make test`.
# Both create .venv on first use and install what the project needs into it.

PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp

.PHONY: demo test bench venv clean results

$(STAMP): pyproject.toml setup.py fusiond/core/_ekf.c fusiond/core/_envelope.c fusiond/core/_clock.c fusiond/core/_dmplag.c fusiond/protocol/_codec.c fusiond/service/_udp.c
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	@# torch first and pinned: an unpinned torch would pull a CUDA build of several GB
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[train,stereo,serial,test,foxglove]'
	@# the bytecode cache, as an install writes it (docs/DEPLOY.md): start-up without it compiles every module
	$(PY) -m compileall -q fusiond stereo >/dev/null
	@touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(PY) -m fusiond demo

test: $(STAMP)
	@$(PY) -m pytest -q; s=$$?; \
	if [ $$s -eq 5 ]; then echo "make test: pytest collected no tests (exit 5): a failure" >&2; fi; \
	exit $$s

bench: $(STAMP)
	$(PY) bench/codec.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .hypothesis
