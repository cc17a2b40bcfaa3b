# Quick start: `make demo` and `make test`. Both create .venv on first use.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# torch is installed first and pinned: this release is the CPU build cached on the
# development machines. The package itself only asks for torch>=2.3.
TORCH_PIN ?= torch==2.13.0
# The kernels an AVX2-only CPU (AMD Zen 3, older Intel) runs, on any x86 CPU: ATen's vectorised
# kernels, oneDNN's convolutions and MKL's matrix products limited to AVX2 (docs/speed.md).
AVX2_ENV := ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 MKL_ENABLE_INSTRUCTIONS=AVX2
# The tests whose results depend on those kernels' float rounding: models and ops.
KERNEL_TESTS := tests/test_model.py tests/test_model_configs.py tests/test_model_head.py tests/test_model_views.py \
	tests/test_ops_conv.py tests/test_ops_iou.py tests/test_ops_points.py tests/test_fast_inference.py tests/test_kernels.py \
	tests/test_attention_options.py tests/test_deploy.py

.PHONY: demo test test-avx2 venv clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet $(TORCH_PIN)
	$(PY) -m pip install --quiet -e '.[dev,deploy]'
	# The official VoD devkit for tests/test_vod_devkit.py (numba); the test skips where it does not install.
	-$(PY) -m pip install --quiet -e '.[devkit]'
	touch $@

venv: $(VENV)/.installed

# Simulate a small VoD-format dataset, train MVFAN on the CPU, evaluate it with the VoD protocol,
# print the table and write figures and a report to runs/demo/ (about 6 minutes on 2 cores).
demo: $(VENV)/.installed
	$(VENV)/bin/mvfan demo --out runs/demo

test: $(VENV)/.installed
	$(PY) -m pytest -q

# The model and ops tests again, as an AVX2-only CPU computes them (what .ci/run also runs).
test-avx2: $(VENV)/.installed
	$(AVX2_ENV) $(PY) -m pytest -q $(KERNEL_TESTS)

clean:
	rm -rf $(VENV) runs build *.egg-info
