#!/usr/bin/env bash
# Install everything the test suite needs on a fresh Debian/Ubuntu machine, then run it.
# Debian packages: chromium (viewer test), espeak-ng + sox (generated speech), libportaudio2
# (sounddevice), pulseaudio + pulseaudio-utils + libasound2-plugins (the virtual microphone and
# speaker the audio tests start: tests/fakes/pulse.py; PortAudio reaches them through ALSA's
# pulse plugin), python3-gi + gir1.2-gst-plugins-base-1.0 (Reachy Mini's SDK, in its own virtual
# environment .venv-reachy/), and python3-venv where a virtual environment is needed (below). The torch pin
# in constraints/test.txt keeps the CPU build for tests only.
#
#   bash scripts/test.sh                 the whole suite, then the numerical comparisons again
#                                        with the CPU kernels limited to AVX2 (x86-64 only)
#   bash scripts/test.sh PYTEST_ARGS...  only what the arguments select
#   PYTHON=/usr/bin/python3 bash scripts/test.sh ...   test with another interpreter
#
# The interpreter (PYTHON, default python3) is used as it is (pyenv, conda, an active venv),
# unless it is externally managed (PEP 668: Debian's and Ubuntu's own python3, where pip refuses
# to install): then the package and its test extras go into a virtual environment, .venv-test/.
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=scripts/python_env.sh
. scripts/python_env.sh

PYTHON="${PYTHON:-python3}"
VENV_DIR=.venv-test
# Comparisons of two float32 computations (chunked vs whole, torch vs onnxruntime) whose
# rounding depends on the CPU kernels; their tolerances come from tests/model/tolerance.py.
NUMERICAL_TESTS=(
  tests/model/test_retention.py
  tests/model/test_translator.py::test_forward_chunk_and_step_agree
  tests/model/test_translator.py::test_step_exports_to_onnx_and_matches_onnxruntime
  tests/model/test_face.py::test_mfcc_face_step_equals_forward_for_any_chunking
  tests/model/test_vqvae.py::test_decode_step_equals_parallel_decode_for_any_chunking
  tests/model/test_export.py::test_decoder_graph_is_one_graph_for_steps_and_the_parallel_form
  tests/model/test_runtime.py::test_onnx_runner_equals_torch_runner
)

if ! command -v "$PYTHON" >/dev/null; then
  echo "scripts/test.sh: PYTHON=$PYTHON: no such interpreter" >&2
  exit 2
fi
apt_install chromium espeak-ng sox libportaudio2 pulseaudio pulseaudio-utils libasound2-plugins
if is_externally_managed "$PYTHON"; then
  echo "$PYTHON is externally managed (PEP 668): testing in the virtual environment $VENV_DIR/" >&2
  make_venv "$PYTHON" "$VENV_DIR"
  PYTHON="$VENV_DIR/bin/python"
fi
"$PYTHON" -m pip install -q -c constraints/test.txt -e ".[train,wav2vec2,dev]"
# Reachy Mini's SDK cannot share the test environment (it pins onnxruntime and websockets to older
# releases and needs PyGObject, which has no wheel): a second virtual environment from Debian's
# python3 that sees Debian's python3-gi; tests/driver/test_reachy_mini_daemon.py runs its daemon
# (--mockup-sim) and client there. GStreamer's introspection data: the daemon loads it at start.
if [ -x /usr/bin/python3 ] && command -v dpkg >/dev/null 2>&1; then
  apt_install python3-gi gir1.2-gst-plugins-base-1.0 python3-venv
  REACHY_VENV=.venv-reachy
  [ -x "$REACHY_VENV/bin/python" ] || /usr/bin/python3 -m venv --system-site-packages "$REACHY_VENV"
  "$REACHY_VENV/bin/python" -m pip install -q ".[reachy]"
  export SPEECHACT_REACHY_PYTHON="$PWD/$REACHY_VENV/bin/python"
fi
"$PYTHON" -m pytest "$@"
if [ $# -eq 0 ] && [ "$(uname -m)" = x86_64 ]; then
  # The same comparisons on AVX2 kernels (oneDNN, MKL, ATen), as on a CPU without AVX-512.
  echo "numerical tests again with the CPU kernels limited to AVX2" >&2
  DNNL_MAX_CPU_ISA=AVX2 MKL_ENABLE_INSTRUCTIONS=AVX2 ATEN_CPU_CAPABILITY=avx2 \
    "$PYTHON" -m pytest -q -m "not slow and not hardware and not gpu and not audio" "${NUMERICAL_TESTS[@]}"
fi
