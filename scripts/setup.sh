#!/usr/bin/env bash
# Idempotent set-up: creates .venv in the repository root and installs LAP
# with its dev and bench extras. Re-runs only when pyproject.toml changed.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
python="${PYTHON:-python3}"
# Debian packages: espeak-ng and sox (speech test audio), libportaudio2 (the microphone),
# mesa-vulkan-drivers and iproute2 (below).
# Installed only when missing; that needs root (CI runs this as root on a fresh machine).
need=()
command -v espeak-ng > /dev/null 2>&1 || need+=(espeak-ng)
command -v sox > /dev/null 2>&1 || need+=(sox)
compgen -G "/usr/lib/*/libportaudio.so.2*" > /dev/null \
    || compgen -G "/usr/lib/libportaudio.so.2*" > /dev/null || need+=(libportaudio2)
# mesa-vulkan-drivers: Mesa's lavapipe, a Vulkan driver on the CPU, for `lap look` (a
# headless Rerun viewer: screenshots of the recordings, checked for blank views)
compgen -G "/usr/share/vulkan/icd.d/lvp_icd*.json" > /dev/null || need+=(mesa-vulkan-drivers)
# iproute2: `ip netns` and veth pairs, the test hosts of the multi-host test (tests/hosts)
[ -x /usr/sbin/ip ] || [ -x /sbin/ip ] || command -v ip > /dev/null 2>&1 || need+=(iproute2)
if [ "${#need[@]}" -gt 0 ]; then
    if [ "$(id -u)" -ne 0 ] || ! command -v apt-get > /dev/null 2>&1; then
        echo "setup: missing Debian packages: ${need[*]}; install them as root:" \
            "apt-get install -y --no-install-recommends ${need[*]}" >&2
        exit 1
    fi
    echo "setup: installing ${need[*]} with apt-get (log: /tmp/lap-apt.log)"
    if ! { apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y \
        --no-install-recommends "${need[@]}"; } > /tmp/lap-apt.log 2>&1; then
        tail -n 30 /tmp/lap-apt.log >&2
        echo "setup: apt-get install ${need[*]} failed; the full log is /tmp/lap-apt.log" >&2
        exit 1
    fi
fi
if ! "$python" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
    echo "setup: Python >= 3.11 is required (found $("$python" --version 2>&1))" >&2
    exit 1
fi
[ -x .venv/bin/python ] || "$python" -m venv .venv
stamp=.venv/.lap-installed
want="$(sha256sum pyproject.toml | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    echo "setup: installing LAP and its pinned dependencies into .venv (log: .venv/install.log)"
    if ! { .venv/bin/python -m pip install --upgrade pip \
        && .venv/bin/python -m pip install -e ".[dev,bench]"; } > .venv/install.log 2>&1; then
        tail -n 30 .venv/install.log >&2
        echo "setup: pip install failed; the full log is .venv/install.log" >&2
        exit 1
    fi
    echo "$want" > "$stamp"
fi
