#!/usr/bin/env bash
# Installs the tetherloc Debian package on a stock Debian root file system booted with
# systemd as PID 1 (systemd-nspawn), and checks what a new user would do with it:
# `systemctl enable --now tetherloc` with the shipped configuration and with a vehicle's
# (serial TMS and MAVLink, ADS1115 on I2C, none of them present), the journal, `systemd-
# analyze verify` and `security`, then `dpkg -r` and `--purge`. A maintainer's command,
# run as root on a Linux machine with debootstrap and systemd-container; not a CI step.
#
#   sudo bash deploy/check-on-image.sh WORKDIR [DEB]
#
# WORKDIR  an empty or earlier work directory: WORKDIR/stock is the stock image (made by
#          debootstrap on the first run, about 300 MB, kept: delete it for a newer one),
#          WORKDIR/root the copy of it each run boots, WORKDIR/check.log the transcript.
# DEB      the package (default: the newest target/debian/tetherloc_*.deb of this
#          machine's architecture; build it with cargo build --release and
#          bash deploy/deb/build.sh).
# SUITE    (environment) the Debian release, default bookworm (the base of Raspberry Pi
#          OS 12); MIRROR (environment) the archive debootstrap fetches from, default
#          debootstrap's own.
#
# Exit status 0 when every check passed; each check prints PASS or FAIL. Results:
# docs/results/deploy-image.md.
set -euo pipefail

die() { echo "check-on-image: $*" >&2; exit 2; }
[ $# -ge 1 ] && [ $# -le 2 ] || die "usage: check-on-image.sh WORKDIR [DEB]"
[ "$(id -u)" = 0 ] || die "must run as root (debootstrap, systemd-nspawn)"
for tool in debootstrap systemd-nspawn nsenter dpkg; do
    command -v "$tool" >/dev/null || die "$tool not found (Debian: apt-get install debootstrap systemd-container util-linux)"
done

here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/.." && pwd)"
work="$(mkdir -p "$1" && cd "$1" && pwd)"
arch="$(dpkg --print-architecture)"
if [ $# -eq 2 ]; then
    deb="$(cd "$(dirname "$2")" && pwd)/$(basename "$2")"
else
    deb="$(ls -t "$repo"/target/debian/tetherloc_*_"$arch".deb 2>/dev/null | head -n 1 || true)"
fi
[ -f "$deb" ] || die "no package${deb:+ at $deb} (cargo build --release && bash deploy/deb/build.sh)"
suite="${SUITE:-bookworm}"
root="$work/root"
log="$work/check.log"
# shellcheck source=deploy/check-common.sh
. "$here/check-common.sh"

stock="$work/stock"
if [ ! -x "$stock/sbin/init" ]; then
    say "== debootstrap $suite (stock: no i2c group, no tetherloc user)"
    rm -rf "$stock" "$stock.part"
    # dbus: every Raspberry Pi OS, Ubuntu and Jetson image has it (debootstrap leaves
    # out Recommends, so systemd comes without it).
    debootstrap --include=dbus "$suite" "$stock.part" ${MIRROR:+"$MIRROR"} >>"$log" 2>&1 \
        || die "debootstrap failed; see $log"
    mv "$stock.part" "$stock"
fi
rm -rf "$root"
cp -a "$stock" "$root"
cp "$deb" "$root/root/"
pkg="/root/$(basename "$deb")"

say "== boot: systemd-nspawn -b"
machine="tetherloc-check-$$"
systemd-nspawn -D "$root" -b --console=pipe --register=no --keep-unit -M "$machine" \
    >"$work/console.log" 2>&1 &
nspawn=$!
leader=""
for _ in $(seq 1 100); do
    leader="$(pgrep -P "$nspawn" 2>/dev/null | head -n 1 || true)"
    [ -n "$leader" ] && break
    sleep 0.1
done
[ -n "$leader" ] || die "systemd-nspawn did not start a container; see $work/console.log"
in_image() { nsenter -t "$leader" -a env SYSTEMD_COLORS=0 SYSTEMD_PAGER= LC_ALL=C "$@"; }
shutdown() {
    in_image systemctl poweroff >/dev/null 2>&1 || kill "$nspawn" 2>/dev/null || true
    wait "$nspawn" 2>/dev/null || true
}
trap shutdown EXIT
state=""
for _ in $(seq 1 60); do
    state="$(in_image systemctl is-system-running 2>/dev/null || true)"
    case "$state" in running|degraded) break ;; esac
    sleep 1
done
say "system state: $state"
check "systemd is PID 1 in the image" in_image sh -c '[ "$(cat /proc/1/comm)" = systemd ]'
in_image sh -c 'echo "image: $(. /etc/os-release; echo "$PRETTY_NAME"), systemd $(systemctl --version | head -n 1 | cut -d" " -f2)"' | tee -a "$log"
check "stock image: no group i2c" in_image sh -c '! getent group i2c'
check "stock image: no user tetherloc" in_image sh -c '! getent passwd tetherloc'

say "== apt-get install $pkg"
check "package installs" in_image env DEBIAN_FRONTEND=noninteractive apt-get install -y -q "$pkg"
check "user tetherloc in dialout and i2c" in_image sh -c 'id -nG tetherloc | tr " " "\n" | grep -qx dialout && id -nG tetherloc | tr " " "\n" | grep -qx i2c'
check "installed, not enabled" in_image sh -c '! systemctl is-enabled -q tetherloc'

say "== systemctl enable --now tetherloc (the shipped configuration: no source enabled)"
in_image systemctl enable --now tetherloc >>"$log" 2>&1 || true
sleep 2
in_image systemctl status tetherloc --no-pager -l 2>&1 | tee -a "$log" || true
check "shipped configuration: exit 78 (EX_CONFIG), not restarted" \
    in_image sh -c '[ "$(systemctl show -p ExecMainStatus --value tetherloc)" = 78 ] && [ "$(systemctl show -p NRestarts --value tetherloc)" = 0 ]'
check "shipped configuration: the journal names the cause" \
    in_image sh -c 'journalctl -u tetherloc -o cat | grep -q "no sensor source"'

say "== a vehicle's configuration (serial TMS, ADS1115, MAVLink on /dev/ttyAMA0; none present)"
in_image sh -c 'cp /etc/tetherloc/config.toml /root/config.shipped &&
    sed -i -e "s/^tms = false/tms = true/" -e "s/^adc = false/adc = true/" \
        -e "s|^address = \"udpin:0.0.0.0:14540\"|address = \"serial:/dev/ttyAMA0:921600\"|" \
        -e "/^\[tms\]/,/^\[tms.alpha_o\]/ s/^transport = \"udp\"/transport = \"serial\"/" \
        /etc/tetherloc/config.toml &&
    diff /root/config.shipped /etc/tetherloc/config.toml' >>"$log" 2>&1 || true
in_image journalctl --rotate >/dev/null 2>&1 || true
in_image systemctl reset-failed tetherloc >/dev/null 2>&1 || true
since="$(in_image date +%s)"
check "systemctl restart tetherloc" in_image systemctl restart tetherloc
# Longer than two watchdog periods (WatchdogSec=5s).
sleep 12
in_image systemctl status tetherloc --no-pager -l 2>&1 | tee -a "$log" || true
in_image journalctl -u tetherloc --no-pager -o short-iso --since "@$since" 2>&1 | tee -a "$log" || true
check "vehicle configuration: active after 12 s, no restart" \
    in_image sh -c '[ "$(systemctl is-active tetherloc)" = active ] && [ "$(systemctl show -p NRestarts --value tetherloc)" = 0 ]'
check "runs as tetherloc with groups dialout and i2c" in_image sh -c \
    'p=$(systemctl show -p MainPID --value tetherloc); [ "$(stat -c %U /proc/$p)" = tetherloc ] &&
     g=$(grep ^Groups: /proc/$p/status); for n in dialout i2c; do echo "$g" | grep -qw "$(getent group $n | cut -d: -f3)" || exit 1; done'
check "journal names each missing device" in_image sh -c "j=\$(journalctl -u tetherloc -o cat --since @$since);
    echo \"\$j\" | grep -q 'tms serial /dev/ttyUSB0: No such file' &&
    echo \"\$j\" | grep -q 'mavlink serial:/dev/ttyAMA0:921600: No such file' &&
    echo \"\$j\" | grep -q 'adc /dev/i2c-1: No such file'"
check "journal: no ANSI escapes" in_image sh -c '! journalctl -u tetherloc -o cat | grep -q "$(printf "\033")"'
check "journal: warnings at priority warning (journalctl -p warning)" \
    in_image sh -c "journalctl -u tetherloc -o cat -p warning --since @$since | grep -q 'No such file' &&
    ! journalctl -u tetherloc -o cat -p warning --since @$since | grep -q 'status: t='"
check "state directory /var/lib/tetherloc owned by tetherloc" \
    in_image sh -c '[ "$(stat -L -c %U /var/lib/tetherloc)" = tetherloc ]'

say "== systemd-analyze"
check "systemd-analyze verify" in_image systemd-analyze verify /lib/systemd/system/tetherloc.service
in_image systemd-analyze security tetherloc --no-pager 2>&1 | tee -a "$log" | grep 'Overall exposure' || true
check "systemd-analyze security <= 1.6" in_image sh -c \
    'l=$(systemd-analyze security tetherloc --no-pager | sed -n "s/.*Overall exposure level for tetherloc.service: \([0-9.]*\).*/\1/p"); echo "exposure $l"; awk -v l="$l" "BEGIN { exit !(l != \"\" && l <= 1.6) }"'

say "== dpkg -r tetherloc, dpkg --purge tetherloc"
check "dpkg -r" in_image dpkg -r tetherloc
check "removed: stopped, no unit, no enablement link, binary gone, conffile kept" in_image sh -c \
    '! systemctl is-active -q tetherloc && [ ! -e /lib/systemd/system/tetherloc.service ] &&
     [ ! -e /usr/lib/systemd/system/tetherloc.service ] &&
     [ ! -e /etc/systemd/system/multi-user.target.wants/tetherloc.service ] &&
     [ ! -e /usr/bin/tetherloc ] && [ -f /etc/tetherloc/config.toml ]'
check "dpkg --purge" in_image dpkg --purge tetherloc
check "purged: no configuration, no state directory, package unknown to dpkg" in_image sh -c \
    '[ ! -e /etc/tetherloc ] && [ ! -e /var/lib/tetherloc ] && [ ! -e /var/lib/private/tetherloc ] &&
     ! dpkg -s tetherloc >/dev/null 2>&1'
check "systemd has no trace of the unit" in_image sh -c \
    '! systemctl list-unit-files tetherloc.service | grep -q tetherloc && ! systemctl --failed | grep -q tetherloc'

if [ "$failed" = 0 ]; then say "ALL PASSED"; else say "SOME CHECKS FAILED (see $log)"; fi
exit "$failed"
