#!/usr/bin/env bash
# Install what `facereg speak` needs outside Python, idempotently: the Debian package espeak-ng
# (its C library libespeak-ng.so.1 gives the audio and the phoneme timings). Skipped when it is
# already there. Usage: tools/install_speech_deps.sh
set -euo pipefail

if command -v espeak-ng >/dev/null && ldconfig -p 2>/dev/null | grep -q libespeak-ng.so.1; then
    echo "install_speech_deps: espeak-ng already installed" >&2
    exit 0
fi
if [[ $(id -u) == 0 ]]; then sudo=""; elif command -v sudo >/dev/null; then sudo="sudo"; else
    echo "install_speech_deps: not root and no sudo; install espeak-ng with your package manager" >&2
    exit 1
fi
echo "install_speech_deps: installing espeak-ng with apt-get" >&2
export DEBIAN_FRONTEND=noninteractive
$sudo apt-get install -y -q --no-install-recommends espeak-ng \
    || { $sudo apt-get update -q && $sudo apt-get install -y -q --no-install-recommends espeak-ng; }
