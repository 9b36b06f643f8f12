#!/usr/bin/env bash
# Debian packages the project needs: libllvm19 lets Mitsuba use its LLVM (llvm_ad_rgb) CPU variant, ~3x faster
# than scalar_rgb. Without it (no root, no apt) everything still works on the scalar variant.
set -u
if ldconfig -p 2>/dev/null | grep -q 'libLLVM-19\|libLLVM.so.19'; then
  exit 0
fi
if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null 2>&1; then
  echo "note: libllvm19 is not installed and cannot be installed here; Mitsuba falls back to scalar_rgb" >&2
  exit 0
fi
echo "installing libllvm19 (Mitsuba's LLVM variant) with apt-get" >&2
export DEBIAN_FRONTEND=noninteractive
(apt-get update -qq && apt-get install -y -qq libllvm19 >/dev/null) \
  || echo "note: apt-get install libllvm19 failed; Mitsuba falls back to scalar_rgb" >&2
exit 0
