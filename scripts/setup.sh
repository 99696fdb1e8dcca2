#!/usr/bin/env bash
# Creates .venv and installs fedrc-edge into it. With --test, also the test tools.
# Without an NVIDIA GPU, the CPU build of torch is installed first (a plain torch
# requirement would pull a CUDA build of several GB); with one, bring your own CUDA build
# or let pip choose.
set -euo pipefail
cd "$(dirname "$0")/.."
extras=""
editable=""
if [ "${1:-}" = "--test" ]; then extras="[test]"; editable="-e"; fi
python3 -m venv .venv
pip=".venv/bin/pip"
export PIP_DISABLE_PIP_VERSION_CHECK=1
if ! .venv/bin/python -c "import torch" 2>/dev/null; then
  if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then
    "$pip" install -q "torch>=2.2,<3"
  else
    "$pip" install -q torch==2.13.0 || "$pip" install -q torch==2.13.0 \
      --index-url https://download.pytorch.org/whl/cpu
  fi
fi
"$pip" install -q $editable ".$extras"
if [ -n "$extras" ]; then
  # The status page's test drives Debian's chromium through Playwright (no browser
  # download); as root with apt, it is installed here, elsewhere that test says it skips.
  if ! command -v chromium >/dev/null 2>&1 && command -v apt-get >/dev/null 2>&1 \
      && [ "$(id -u)" = 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium \
      >/dev/null
  fi
  # Flower's own FedAvg/FedAvgM/FedAdam code is a test oracle here. Its pins (typer 0.20,
  # under which this tool's --help prints "\[default: ...]", rich 14, protobuf 6) would
  # change this tool's own dependencies, so in .venv flwr comes without them.
  "$pip" install -q --no-deps "flwr==1.42.0"
  # The flower extra is tested with its real dependencies in an environment of its own.
  python3 -m venv .venv-flower
  .venv-flower/bin/python -c "import torch" 2>/dev/null \
    || .venv-flower/bin/pip install -q torch==2.13.0 \
    || .venv-flower/bin/pip install -q torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
  .venv-flower/bin/pip install -q -e ".[flower]" "pytest>=7"
fi
