#!/usr/bin/env bash
# Install (or update) the rock-breaker edge service on the breaker PC.
#
#   sudo deploy/install.sh [--gige-iface IFACE]... [--root DIR] [--no-venv] [--no-start]
#
# Idempotent: running it again updates the software and the unit, keeps the
# site's /etc/rockbreaker/service.toml and calibration, and rewrites the host
# set-up files with the same content.
#   - venv under /opt/rockbreaker/venv: the dependencies exactly as pinned, with
#     their sha256, in deploy/requirements.lock (pip --require-hashes), then this
#     source tree built with the locked setuptools, nothing else fetched
#   - config under /etc/rockbreaker (production service.toml copied only once)
#   - system user "rockbreaker"; unit /etc/systemd/system/rockbreaker-edge.service
#   - GigE: MTU 9000 on each camera interface, large socket receive buffers
#   - CAN: can0 at 250 kbit/s through systemd-networkd (deploy/can0.network)
# --root DIR installs into DIR instead of / and skips the commands that change
# the running host (user, sysctl, systemctl); --no-venv skips the Python install.
set -euo pipefail

SOURCE_DIR=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
ROOT=""
GIGE_IFACES=()
MAKE_VENV=1
START=1

usage() {
    sed -n '2,17p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'
}

while [ $# -gt 0 ]; do
    case "$1" in
        --gige-iface) GIGE_IFACES+=("${2:?--gige-iface needs an interface name}"); shift 2 ;;
        --root) ROOT=$(realpath -m "${2:?--root needs a directory}"); shift 2 ;;
        --no-venv) MAKE_VENV=0; shift ;;
        --no-start) START=0; shift ;;
        -h|--help) usage; exit 0 ;;
        *) echo "install.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
    esac
done

LIVE_HOST=1
if [ -n "$ROOT" ]; then
    LIVE_HOST=0
elif [ "$(id -u)" -ne 0 ]; then
    echo "install.sh: run as root (or with --root DIR for a staged install)" >&2
    exit 1
fi

OPT="$ROOT/opt/rockbreaker"
ETC="$ROOT/etc/rockbreaker"
UNIT_DIR="$ROOT/etc/systemd/system"
NETWORK_DIR="$ROOT/etc/systemd/network"
SYSCTL_DIR="$ROOT/etc/sysctl.d"
UDEV_DIR="$ROOT/etc/udev/rules.d"

install -d -m 0755 "$OPT" "$OPT/docs" "$UNIT_DIR" "$NETWORK_DIR" "$SYSCTL_DIR" "$UDEV_DIR"
install -d -m 0750 "$ETC"

if [ "$MAKE_VENV" -eq 1 ]; then
    [ -x "$OPT/venv/bin/python" ] || python3 -m venv "$OPT/venv"
    "$OPT/venv/bin/pip" install --quiet --require-hashes --no-deps --only-binary=:all: \
        -r "$SOURCE_DIR/deploy/requirements.lock"
    "$OPT/venv/bin/pip" install --quiet --no-deps --no-build-isolation --no-index --upgrade \
        "$SOURCE_DIR"
    "$OPT/venv/bin/pip" check
fi

# The site config is the operator's: install the production template only once.
if [ ! -e "$ETC/service.toml" ]; then
    install -m 0640 "$SOURCE_DIR/deploy/service.toml" "$ETC/service.toml"
fi
install -m 0644 "$SOURCE_DIR/deploy/service.toml" "$ETC/service.toml.example"
install -m 0644 "$SOURCE_DIR/deploy/rockbreaker-edge.service" \
    "$UNIT_DIR/rockbreaker-edge.service"
if [ -d "$SOURCE_DIR/docs" ]; then
    cp -r "$SOURCE_DIR/docs/." "$OPT/docs/"
fi

# GigE Vision: two cameras streaming need jumbo frames and big receive buffers.
cat > "$SYSCTL_DIR/60-rockbreaker-gige.conf" <<'SYSCTL'
# Rock-breaker edge: two GigE ToF cameras stream into these buffers.
net.core.rmem_max = 33554432
net.core.rmem_default = 33554432
SYSCTL
for iface in "${GIGE_IFACES[@]}"; do
    cat > "$NETWORK_DIR/60-rockbreaker-gige-$iface.network" <<NETWORK
# Rock-breaker edge: GigE camera link $iface (jumbo frames).
[Match]
Name=$iface

[Link]
MTUBytes=9000

[Network]
LinkLocalAddressing=ipv4
NETWORK
done

# CAN: the boom link's socketcan interface, configured by systemd-networkd; its
# transmit queue length (networkd has no key for it) by a udev rule.
for network in "$SOURCE_DIR"/deploy/can0.network "$SOURCE_DIR"/deploy/network/*.network; do
    [ -f "$network" ] || continue
    install -m 0644 "$network" "$NETWORK_DIR/$(basename "$network")"
done
for rule in "$SOURCE_DIR"/deploy/network/*.rules; do
    [ -f "$rule" ] || continue
    install -m 0644 "$rule" "$UDEV_DIR/$(basename "$rule")"
done

if [ "$LIVE_HOST" -eq 1 ]; then
    getent group rockbreaker >/dev/null || groupadd --system rockbreaker
    getent passwd rockbreaker >/dev/null || useradd --system --gid rockbreaker \
        --home-dir /var/lib/rockbreaker --no-create-home --shell /usr/sbin/nologin rockbreaker
    chgrp rockbreaker "$ETC" "$ETC/service.toml"
    if [ "$MAKE_VENV" -eq 1 ]; then
        # Compile the pipeline's numba loops into the unit's cache directory now, as the
        # service user: otherwise the first start spends tens of seconds compiling. From
        # a neutral directory and with -P (no script or working directory on sys.path):
        # run from a checkout, `-m edge.warm_up` would compile the checkout, not the venv.
        install -d -m 0750 -o rockbreaker -g rockbreaker /var/cache/rockbreaker
        (cd /var/cache/rockbreaker && runuser -u rockbreaker -- \
            env NUMBA_CACHE_DIR=/var/cache/rockbreaker "$OPT/venv/bin/python" -P -m edge.warm_up)
    fi
    sysctl --quiet --load "$SYSCTL_DIR/60-rockbreaker-gige.conf"
    udevadm control --reload
    udevadm trigger --subsystem-match=net --action=add
    systemctl enable --quiet systemd-networkd
    systemctl restart systemd-networkd
    systemctl daemon-reload
    systemctl enable --quiet rockbreaker-edge.service
    if [ "$START" -eq 1 ]; then
        systemctl restart rockbreaker-edge.service
    fi
fi
echo "installed rockbreaker-edge into ${ROOT:-/}"
