#!/bin/sh
# Install Prometheus and promtool (Debian package `prometheus`) for the fleet-metrics tests.
# Idempotent; skips with a message where it cannot install (the prometheus tests then skip).
set -u
if command -v prometheus >/dev/null 2>&1 && command -v promtool >/dev/null 2>&1; then
    exit 0
fi
sh "$(dirname "$0")/../install_apt.sh" prometheus prometheus promtool
command -v prometheus >/dev/null 2>&1 || exit 0
SUDO=""
[ "$(id -u)" != "0" ] && command -v sudo >/dev/null 2>&1 && SUDO="sudo -n"
# The Debian package starts a system service; the tests run their own server.
if command -v systemctl >/dev/null 2>&1; then $SUDO systemctl disable --now prometheus >/dev/null 2>&1 || true; fi
echo "deploy/prometheus/install.sh: $(prometheus --version 2>&1 | head -1)"
