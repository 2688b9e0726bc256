#!/bin/sh
# Install a Debian package unless the commands it provides are already there:
#   deploy/install_apt.sh PACKAGE COMMAND...
# Used by `make setup` for test tools (ethtool: the fault tests' userspace link impairer;
# prometheus via deploy/prometheus/install.sh).
# Idempotent; skips with a message where apt-get is not available, we are not root (and have
# no sudo), or the install fails: the tests that need the tool then skip and say why.
set -u
package="$1"
shift
missing=""
for cmd in "$@"; do
    command -v "$cmd" >/dev/null 2>&1 || [ -x "/usr/sbin/$cmd" ] || [ -x "/sbin/$cmd" ] || missing="$missing $cmd"
done
[ -z "$missing" ] && exit 0
if ! command -v apt-get >/dev/null 2>&1; then
    echo "deploy/install_apt.sh: apt-get not available; $package not installed (needed for:$missing)"
    exit 0
fi
SUDO=""
if [ "$(id -u)" != "0" ]; then
    if command -v sudo >/dev/null 2>&1; then SUDO="sudo -n"; else
        echo "deploy/install_apt.sh: not root and no sudo; $package not installed (needed for:$missing)"
        exit 0
    fi
fi
export DEBIAN_FRONTEND=noninteractive
if ! { $SUDO apt-get install -y -qq --no-install-recommends "$package" || { $SUDO apt-get update -qq && $SUDO apt-get install -y -qq --no-install-recommends "$package"; }; } >/dev/null 2>&1; then
    echo "deploy/install_apt.sh: apt-get install $package failed (needed for:$missing)"
    exit 0
fi
echo "deploy/install_apt.sh: installed $package"
