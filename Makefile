# Quick start: `make demo` and `make test`. Both create .venv on first use.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# torch is installed first and pinned: this release is the CPU build cached on the
# development machines. The package itself only asks for torch>=2.3.
TORCH_PIN ?= torch==2.13.0

.PHONY: demo test venv clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet $(TORCH_PIN)
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $@

venv: $(VENV)/.installed

# Simulate a small VoD-format dataset, train MVFAN on the CPU, evaluate it with the VoD protocol,
# print the table and write figures and a report to runs/demo/ (about 6 minutes on 2 cores).
demo: $(VENV)/.installed
	$(VENV)/bin/mvfan demo --out runs/demo

test: $(VENV)/.installed
	$(PY) -m pytest -q

clean:
	rm -rf $(VENV) runs build *.egg-info
