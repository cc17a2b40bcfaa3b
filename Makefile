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

# Until training lands, the demo simulates a small VoD-format dataset and inspects it.
demo: $(VENV)/.installed
	$(VENV)/bin/mvfan simulate --format vod --out runs/demo/vod_sim --frames 200 --scans 1 --seed 0 --overwrite
	$(VENV)/bin/mvfan inspect --dataset vod --root runs/demo/vod_sim --split train

test: $(VENV)/.installed
	$(PY) -m pytest -q

clean:
	rm -rf $(VENV) runs build *.egg-info
