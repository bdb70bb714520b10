#!/usr/bin/env bash
# Installs the system libraries hhcal needs, only when they are missing.
set -euo pipefail
if ! ls /usr/lib/*/libLLVM-19.so* >/dev/null 2>&1 && ! ls /usr/lib/*/libLLVM.so.19* >/dev/null 2>&1; then
  if [ "$(id -u)" != "0" ]; then
    echo "hhcal setup: libllvm19 is missing; run 'sudo apt-get install -y libllvm19' (Mitsuba's CPU JIT needs it)" >&2
    exit 1
  fi
  echo "hhcal setup: installing libllvm19 (Mitsuba's CPU JIT backend)"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19 >/dev/null
fi
