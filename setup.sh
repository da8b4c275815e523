#!/usr/bin/env bash
# One-step install and run.
#   ./setup.sh sim  [omnitilt sim options]   install the system and run it on the simulated twin
#   ./setup.sh test [pytest options]         install the test tools and run lint, types and the tests
#   ./setup.sh install                       install the system only
# Debian packages come from apt (as root, or through sudo), Python packages into ./.venv.
set -euo pipefail
cd "$(dirname "$0")"
mode="${1:-sim}"
[ $# -gt 0 ] && shift

case "$mode" in
  sim|install) apt_pkgs=(libusb-1.0-0 libhidapi-hidraw0 libgomp1 libgl1 libegl1) ; extras="" ;;
  test) apt_pkgs=(libusb-1.0-0 libhidapi-hidraw0 libgomp1 libgl1 libegl1 chromium fonts-dejavu-core) ; extras="[dev]" ;;
  *) echo "setup.sh: unknown mode '$mode'; use sim, test or install" >&2; exit 2 ;;
esac

# --- Debian packages (only what is missing) ---------------------------------------------------
missing=()
for p in "${apt_pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
py=""
for cand in python3.11 python3; do
  if command -v "$cand" >/dev/null && "$cand" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then
    py="$cand"; break
  fi
done
if [ -z "$py" ]; then missing+=(python3.11); fi
if [ -n "$py" ] && ! "$py" -c 'import ensurepip, venv' 2>/dev/null; then missing+=(python3.11-venv); fi
if [ ${#missing[@]} -gt 0 ]; then
  sudo=""; [ "$(id -u)" -ne 0 ] && sudo="sudo"
  echo "setup.sh: installing Debian packages: ${missing[*]}"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
  [ -z "$py" ] && py=python3.11
fi

# --- Python packages ---------------------------------------------------------------------------
if [ ! -x .venv/bin/python ]; then
  echo "setup.sh: creating .venv with $py"
  "$py" -m venv .venv
fi
stamp=".venv/.omnitilt-installed$extras"
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  echo "setup.sh: installing omnitilt$extras into .venv (first time takes a few minutes)"
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -e ".$extras"
  touch "$stamp"
fi

# compiled kernels: numba compiles them on the first import after a change and caches the machine code
# next to the sources; doing it here keeps that first import out of a running system's start-up
echo "setup.sh: loading the compiled kernels (compiling them the first time takes about half a minute)"
.venv/bin/python -c "import backend.perception, backend.control, drivers.twin"

case "$mode" in
  install) echo "setup.sh: installed; run .venv/bin/omnitilt --help" ;;
  sim) exec .venv/bin/omnitilt sim "$@" ;;
  test)
    echo "setup.sh: ruff check"; .venv/bin/ruff check .
    echo "setup.sh: ruff format --check"; .venv/bin/ruff format --check .
    echo "setup.sh: mypy"; .venv/bin/mypy
    echo "setup.sh: pytest"; exec .venv/bin/pytest -q "$@"
    ;;
esac
