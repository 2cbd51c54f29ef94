#!/usr/bin/env bash
# Cross-builds tetherloc for aarch64 (Raspberry Pi 4/5, Jetson) with Debian's own Rust
# toolchain and cross linker in a Debian chroot on an x86_64 machine, and checks the
# result under qemu user-mode emulation: `--help`, `solve`, `sim`, `evaluate`, `replay`
# (with and without a GP model) and the README's daemon dry-run, each compared with an
# x86_64 build of the same commit by the same compiler; `bench gp --portable`; the test
# suite for the target; the arm64 Debian package (deploy/deb/build.sh). A maintainer's
# command, run as root on a Linux x86_64 machine with debootstrap; not a CI step. The
# toolchain is trixie's rustc-web, cargo-web and libstd-rust-web-dev:arm64 (1.96): its
# rustc and cargo (1.85) are older than the crate's rust-version.
#
#   sudo bash deploy/check-aarch64.sh WORKDIR
#
# WORKDIR  an empty or earlier work directory: WORKDIR/chroot is the Debian chroot (made
#          by debootstrap on the first run, some 4 GB with the toolchains, kept: delete
#          it for a newer one); WORKDIR/chroot/build holds cargo's home, the target
#          directory (kept: later runs are incremental), the outputs compared and the
#          package; WORKDIR/check.log the transcript. The repository is bind-mounted
#          read-only at /src in the chroot.
# SUITE    (environment) the Debian release, default trixie (a binary that needs glibc
#          2.39); bookworm builds one for glibc 2.35 and later (Raspberry Pi OS 12,
#          Ubuntu 22.04). MIRROR (environment) the archive debootstrap fetches from,
#          default debootstrap's own; the chroot also gets the release's -updates suite
#          from it and its -security suite from SECURITY_MIRROR (environment; default the
#          mirror's path with debian replaced by debian-security). bookworm's own
#          qemu-user (7.2) hangs on the threaded commands (a GP replay, the daemon):
#          there use TESTS=none and run the emulated checks under a newer qemu.
# TESTS    (environment) all (default: cargo test --release for the target, every test
#          under emulation: over an hour on 2 cores), lib (the library's unit tests, a
#          few minutes) or none.
# JOBS     (environment) cargo's jobs, default 2.
#
# The chroot gets the host's local CA certificates (/usr/local/share/ca-certificates),
# for a host behind a TLS-inspecting proxy; crates come from cargo's default registry,
# pymavlink (for tests/daemon_cli.rs's cross-check) from PyPI. The binfmt_misc entry
# qemu-aarch64 is registered for the run when the host has none (tests spawn the aarch64
# binary) and removed at the end. Exit status 0 when every check passed; each check
# prints PASS or FAIL. Under emulation three tests of the daemon in real time fail (too
# slow for 50 Hz: see the results). Results: docs/results/deploy-aarch64.md.
set -euo pipefail

die() { echo "check-aarch64: $*" >&2; exit 2; }
[ $# -eq 1 ] || die "usage: check-aarch64.sh WORKDIR"
[ "$(id -u)" = 0 ] || die "must run as root (debootstrap, chroot, mount)"
[ "$(uname -m)" = x86_64 ] || die "an x86_64 host is assumed (the comparison build is x86_64)"
for tool in debootstrap chroot mount umount; do
    command -v "$tool" >/dev/null || die "$tool not found (Debian: apt-get install debootstrap)"
done

here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/.." && pwd)"
work="$(mkdir -p "$1" && cd "$1" && pwd)"
suite="${SUITE:-trixie}"
tests="${TESTS:-all}"
jobs="${JOBS:-2}"
rust_pkgs="rustc-web cargo-web libstd-rust-web-dev:arm64"
case "$tests" in all|lib|none) ;; *) die "TESTS must be all, lib or none, not $tests" ;; esac
root="$work/chroot"
log="$work/check.log"
# shellcheck source=deploy/check-common.sh
. "$here/check-common.sh"

if [ ! -x "$root/usr/bin/apt-get" ]; then
    say "== debootstrap $suite"
    rm -rf "$root" "$root.part"
    debootstrap --variant=minbase --include=ca-certificates "$suite" "$root.part" \
        ${MIRROR:+"$MIRROR"} >>"$log" 2>&1 || die "debootstrap failed; see $log"
    mv "$root.part" "$root"
fi

# The release's updates and security suites beside its main one: bookworm's rustc-web
# 1.96 is only in bookworm-security (its bookworm one is 1.85). The security archive is
# taken at the main archive's path with debian-security for debian, or SECURITY_MIRROR.
sources="$root/etc/apt/sources.list"
main_url="$(sed -n "s|^deb \([^ ]*\) $suite main.*|\1|p" "$sources" | head -n 1)"
if [ -n "$main_url" ]; then
    grep -q " $suite-updates " "$sources" || echo "deb $main_url $suite-updates main" >>"$sources"
    grep -q " $suite-security " "$sources" \
        || echo "deb ${SECURITY_MIRROR:-${main_url%/debian}/debian-security} $suite-security main" >>"$sources"
fi

mounted=()
binfmt_mounted=0
binfmt_ours=0
cleanup() {
    local i
    for ((i = ${#mounted[@]} - 1; i >= 0; i--)); do
        umount -R "${mounted[$i]}" 2>/dev/null || umount -l "${mounted[$i]}" 2>/dev/null || true
    done
    if [ "$binfmt_ours" = 1 ]; then echo -1 > /proc/sys/fs/binfmt_misc/qemu-aarch64 || true; fi
    if [ "$binfmt_mounted" = 1 ]; then umount /proc/sys/fs/binfmt_misc || true; fi
}
trap cleanup EXIT
trap "exit 130" INT TERM
mkdir -p "$root/src" "$root/build"
mount -t proc proc "$root/proc" && mounted+=("$root/proc")
mount -t sysfs sysfs "$root/sys" && mounted+=("$root/sys")
mount --rbind /dev "$root/dev" && mount --make-rslave "$root/dev" && mounted+=("$root/dev")
mount --bind "$repo" "$root/src" && mounted+=("$root/src")
mount -o remount,bind,ro "$root/src"
cp /etc/resolv.conf "$root/etc/resolv.conf"
if ls /usr/local/share/ca-certificates/*.crt >/dev/null 2>&1; then
    mkdir -p "$root/usr/local/share/ca-certificates"
    cp /usr/local/share/ca-certificates/*.crt "$root/usr/local/share/ca-certificates/"
fi

# Everything in the chroot runs with a clean environment (none of the host's proxies,
# package-manager settings or CA overrides leak in).
in_root() {
    chroot "$root" env -i PATH=/usr/sbin:/usr/bin:/sbin:/bin HOME=/root LC_ALL=C.UTF-8 \
        DEBIAN_FRONTEND=noninteractive CARGO_HOME=/build/cargo-home \
        CARGO_TARGET_DIR=/build/target CARGO_BUILD_JOBS="$jobs" CARGO_TERM_COLOR=never \
        CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc \
        CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER="qemu-aarch64 -L /usr/aarch64-linux-gnu" \
        QEMU_LD_PREFIX=/usr/aarch64-linux-gnu TETHERLOC_PYTHON=/build/venv/bin/python \
        bash -c "cd /src && $1"
}

say "== apt: arm64 multiarch, $rust_pkgs, the cross linker, qemu-user"
in_root "update-ca-certificates" >>"$log" 2>&1
in_root "dpkg --add-architecture arm64 && apt-get update -q" >>"$log" 2>&1 || die "apt-get update failed; see $log"
in_root "apt-get install -y -q --no-install-recommends $rust_pkgs gcc-aarch64-linux-gnu \
    libc6-dev-arm64-cross qemu-user dpkg-dev file python3 python3-venv" >>"$log" 2>&1 \
    || die "apt-get install failed; see $log"
in_root "[ -x /build/venv/bin/python ] || python3 -m venv /build/venv; \
    /build/venv/bin/pip install --quiet --disable-pip-version-check pymavlink" >>"$log" 2>&1 \
    || say "(pymavlink not installed: tests/daemon_cli.rs skips its cross-check)"
{
    in_root 'echo "chroot: $(. /etc/os-release; echo "$PRETTY_NAME")"; rustc --version; cargo --version
        aarch64-linux-gnu-gcc --version | head -n 1; qemu-aarch64 --version | head -n 1
        echo "host: $(uname -srm), $(nproc) cores"'
} 2>&1 | tee -a "$log"
check "/usr/lib/rustlib/aarch64-unknown-linux-gnu (the target's standard library)" \
    in_root "ls /usr/lib/rustlib/aarch64-unknown-linux-gnu/lib/libstd-*.rlib"

# The binfmt_misc entry (tests spawn the binary, the runner only wraps the test
# executables). F: the kernel opens the chroot's static qemu-aarch64 now, so the entry
# works inside the chroot and needs no path there.
if [ ! -e /proc/sys/fs/binfmt_misc/register ]; then
    mount -t binfmt_misc binfmt_misc /proc/sys/fs/binfmt_misc && binfmt_mounted=1
fi
if [ ! -e /proc/sys/fs/binfmt_misc/qemu-aarch64 ]; then
    printf '%s' ':qemu-aarch64:M::\x7fELF\x02\x01\x01\x00\x00\x00\x00\x00\x00\x00\x00\x00\x02\x00\xb7\x00:\xff\xff\xff\xff\xff\xff\xff\x00\xff\xff\xff\xff\xff\xff\xff\xff\xfe\xff\xff\xff:'"$root"'/usr/bin/qemu-aarch64:F' \
        > /proc/sys/fs/binfmt_misc/register && binfmt_ours=1
fi
check "binfmt_misc: qemu-aarch64 registered" test -e /proc/sys/fs/binfmt_misc/qemu-aarch64

say "== cargo build --release: x86_64 (for comparison) and aarch64, the same compiler"
check "cargo build --locked --release (x86_64)" in_root "cargo build --locked --release"
check "cargo build --locked --release --target aarch64-unknown-linux-gnu" \
    in_root "cargo build --locked --release --target aarch64-unknown-linux-gnu"
X=/build/target/release/tetherloc
A=/build/target/aarch64-unknown-linux-gnu/release/tetherloc
in_root "file $A" | tee -a "$log"
check "the binary is an aarch64 ELF" in_root "file -L $A | grep -q 'ARM aarch64'"
in_root "ls -l $A; aarch64-linux-gnu-readelf -d $A | grep NEEDED" >>"$log" 2>&1 || true
# The newest glibc symbol version it needs: it does not start on an older glibc (Debian
# 12 and Raspberry Pi OS 12 have 2.36, Ubuntu 22.04 2.35); SUITE sets the chroot's glibc.
in_root "aarch64-linux-gnu-objdump -T $A | grep -o 'GLIBC_[0-9.]*' | sort -uV | tail -n 1 |
    sed 's/^GLIBC_/needs glibc >= /'" 2>&1 | tee -a "$log" || true

# Two-file numeric comparison (CSV or JSON): text cells must be equal, numbers may differ;
# prints the largest absolute difference and where. Exit 1 on a structural difference or
# a difference above TOL.
in_root 'cat > /build/compare.py' <<'EOF'
import csv, json, sys
a, b, tol = sys.argv[1], sys.argv[2], float(sys.argv[3])
def num(s):
    try:
        return float(s)
    except (TypeError, ValueError):
        return None
def cells(path):
    text = open(path).read()
    if path.endswith(".json") or text.lstrip().startswith(("{", "[")):
        out = []
        for n, line in enumerate(text.splitlines() if path.endswith(".jsonl") else [text]):
            def walk(v, key):
                if isinstance(v, dict):
                    for k in v: walk(v[k], key + "." + k)
                elif isinstance(v, list):
                    for i, x in enumerate(v): walk(x, "%s[%d]" % (key, i))
                else:
                    out.append(("%d%s" % (n, key), v))
            walk(json.loads(line), "")
        return out
    rows = list(csv.reader(text.splitlines()))
    head = rows[0]
    return [("row %d %s" % (r, head[c] if c < len(head) else c), v)
            for r, row in enumerate(rows[1:], 1) for c, v in enumerate(row)]
ca, cb = cells(a), cells(b)
if len(ca) != len(cb):
    sys.exit("different sizes: %d vs %d cells" % (len(ca), len(cb)))
worst, where, ndiff, rel = 0.0, "", 0, 0.0
for (ka, va), (kb, vb) in zip(ca, cb):
    if ka != kb:
        sys.exit("different layout: %s vs %s" % (ka, kb))
    if isinstance(va, bool) or isinstance(vb, bool) or va is None or vb is None:
        fa, fb = None, None
    else:
        fa, fb = num(va), num(vb)
    if fa is None or fb is None:
        if va != vb:
            sys.exit("%s: %r vs %r" % (ka, va, vb))
        continue
    d = abs(fa - fb)
    if d != d and fa != fa and fb != fb:
        continue
    if d > 0:
        ndiff += 1
        rel = max(rel, d / max(abs(fa), abs(fb)))
    if d > worst or d != d:
        worst, where = d, ka
print("%d cells, %d differ, largest |difference| %.3g%s, largest relative %.2g" % (
      len(ca), ndiff, worst, (" at " + where) if where else "", rel))
sys.exit(0 if worst <= tol else 1)
EOF
# compare NAME TOL FILE_X FILE_A: both outputs, the largest difference on a PASS/FAIL line
compare() {
    local name="$1" tol="$2" fx="$3" fa="$4" res
    if res="$(in_root "python3 /build/compare.py $fx $fa $tol" 2>&1)"; then
        say "PASS $name (x86_64 vs aarch64: $res)"
    else
        say "FAIL $name (x86_64 vs aarch64: $res)"; failed=1
    fi
}
qa() { in_root "qemu-aarch64 -L /usr/aarch64-linux-gnu $A $1"; }
# both ARGS: the command under qemu with the aarch64 build (each @ in ARGS becomes a), then
# with the x86_64 build (@ becomes x)
both() { qa "${1//@/a}" && in_root "$X ${1//@/x}"; }
o=/build/out
in_root "rm -rf $o && mkdir -p $o"

say "== under qemu-aarch64: the commands, each compared with the x86_64 build"
check "tetherloc --help" both "--help > $o/help.@.txt"
in_root "cat $o/help.a.txt" >>"$log" 2>&1 || true
check "--help: the same text" in_root "cmp $o/help.a.txt $o/help.x.txt"
solve="solve --alpha-o 0.1 --beta-o 0.6 --beta-d 0.8 --length 3 --json"
check "tetherloc $solve" both "$solve > $o/solve.@.json"
compare "solve --json" 1e-12 $o/solve.x.json $o/solve.a.json
# Angles no hanging chain has (the base end steeper than the drone end): the same refusal.
bad="solve --alpha-o 0.1 --beta-o 0.8 --beta-d 0.6 --length 3"
check "tetherloc $bad: refused, exit 1" both "$bad 2> $o/bad.@.txt; [ \$? = 1 ]"
in_root "cat $o/bad.a.txt" 2>&1 | tee -a "$log" || true
check "the refusal: the same message" in_root "cmp $o/bad.a.txt $o/bad.x.txt"
# The paper's Table II sample (README, Install).
qa "solve --alpha-o 1.774 --beta-o 0.841 --beta-d 1.117 --length 4.284" 2>&1 | tee -a "$log" || true
check "tetherloc sim --laps 0.5 (a short flight)" both "sim --laps 0.5 --seed 3 -o $o/flight.@.csv"
compare "sim: the simulated flight" 1e-9 $o/flight.x.csv $o/flight.a.csv
# Both builds evaluate and replay the same flight, the x86_64 build's.
check "tetherloc evaluate --json" both "evaluate $o/flight.x.csv --json > $o/eval.@.json"
compare "evaluate --json" 1e-9 $o/eval.x.json $o/eval.a.json
for solver in fused closed_form; do
    check "tetherloc replay --solver $solver" both "replay $o/flight.x.csv --solver $solver -o $o/replay-$solver.@.csv"
    compare "replay --solver $solver, per row" 1e-9 $o/replay-$solver.x.csv $o/replay-$solver.a.csv
done
check "tetherloc replay --model gp16 (the GP correction)" \
    both "replay tests/golden/short_flight.csv --solver closed_form --model tests/golden/gp16.model.json -o $o/replay-gp.@.csv"
compare "replay --model gp16, per row" 1e-9 $o/replay-gp.x.csv $o/replay-gp.a.csv
# The README's first command, as fast as possible and for 20 s of the flight, recording
# what the estimator ran; then as written (real time, text) for 5 s. The daemon's output
# depends on the wall clock (its t_s, the checks that use it), so the two builds' runs are
# summarised, not compared row by row: each build replays the aarch64 run's recording,
# and those are compared.
run="run --sim --dry-run --format json --pace 0 --duration 20"
check "tetherloc $run --record" both "$run --record $o/run.@.log.csv > $o/run.@.jsonl"
in_root 'cat > /build/summary.py' <<'EOF'
import json, sys, collections
rows = [json.loads(l) for l in open(sys.argv[1])]
err = sorted(r["err_m"] for r in rows if r.get("err_m") is not None)
st = collections.Counter(r["status"] for r in rows)
q = lambda p: err[min(len(err) - 1, int(p * len(err)))] if err else float("nan")
print("%d estimates, status %s, error vs truth median %.4f m, p95 %.4f m, max %.4f m"
      % (len(rows), dict(st), q(0.5), q(0.95), err[-1] if err else float("nan")))
sys.exit(0 if rows else 1)
EOF
for b in a x; do
    in_root "python3 /build/summary.py $o/run.$b.jsonl | sed 's/^/run --sim ($b): /'" 2>&1 | tee -a "$log" || failed=1
done
check "tetherloc replay of the aarch64 run's recording" both "replay $o/run.a.log.csv -o $o/run-replay.@.csv"
compare "replay of the run's recording, per row" 1e-9 $o/run-replay.x.csv $o/run-replay.a.csv
check "tetherloc run --sim --dry-run --duration 5" qa "run --sim --dry-run --duration 5 > $o/run5.a.txt"
in_root "tail -n 2 $o/run5.a.txt" 2>&1 | tee -a "$log" || true
# Timings under emulation say nothing about an ARM CPU: the check is that the portable
# path runs, agrees with the naive prediction, and its checksum (the sum of every mean and
# variance predicted) is the x86_64 portable path's.
say "(bench gp under qemu: its us/sample are the emulator's, not an ARM CPU's)"
check "tetherloc bench gp --portable --samples 2000" both "bench gp --portable --samples 2000 > $o/bench-gp.@.txt"
in_root "cat $o/bench-gp.a.txt" 2>&1 | tee -a "$log" || true
in_root "grep -h agreement $o/bench-gp.x.txt | sed 's/^/x86_64: /'" 2>&1 | tee -a "$log" || true

if [ "$tests" != none ]; then
    say "== cargo test --release --target aarch64-unknown-linux-gnu ($tests), under qemu-aarch64"
    sel=""
    [ "$tests" = lib ] && sel="--lib"
    if in_root "cargo test --locked --release --target aarch64-unknown-linux-gnu $sel \
            --no-fail-fast 2>&1" > "$work/test.log"; then
        say "PASS cargo test ($tests) for aarch64 under emulation"
    else
        say "FAIL cargo test ($tests) for aarch64 under emulation (see $work/test.log)"; failed=1
    fi
    cat "$work/test.log" >>"$log"
    awk '/Running /{b = ($2 == "unittests") ? $3 : $2} /^test result:/{print "  " b ": " $0}' "$work/test.log" | tee -a "$log"
    grep -E '^test .* FAILED$|SKIPPED|skipped' "$work/test.log" | sort -u | tee -a "$log" || true
fi

say "== the arm64 Debian package"
check "deploy/deb/build.sh --arch arm64" in_root "mkdir -p /build/debian && bash deploy/deb/build.sh --binary $A --arch arm64 --out /build/debian > /build/debian/path"
deb="$(cat "$root/build/debian/path" 2>/dev/null || true)"
in_root "dpkg-deb -I $deb; dpkg-deb -c $deb" 2>&1 | tee -a "$log" || true
check "package: Architecture arm64" in_root "[ \"\$(dpkg-deb -f $deb Architecture)\" = arm64 ]"
check "package: usr/bin/tetherloc is the aarch64 binary" in_root "rm -rf /build/debian/x && dpkg-deb -x $deb /build/debian/x &&
    cmp /build/debian/x/usr/bin/tetherloc $A && file /build/debian/x/usr/bin/tetherloc | grep -q 'ARM aarch64'"
check "package: the unit, the conffile, the udev rule" in_root "c=\$(dpkg-deb -c $deb);
    echo \"\$c\" | grep -q ./usr/lib/systemd/system/tetherloc.service &&
    echo \"\$c\" | grep -q ./etc/tetherloc/config.toml &&
    echo \"\$c\" | grep -q ./usr/lib/udev/rules.d/60-tetherloc-i2c.rules &&
    [ \"\$(dpkg-deb --ctrl-tarfile $deb | tar -xOf - ./conffiles)\" = /etc/tetherloc/config.toml ]"
check "the packaged binary runs (qemu-aarch64)" in_root "qemu-aarch64 -L /usr/aarch64-linux-gnu /build/debian/x/usr/bin/tetherloc --version"
say "package: WORKDIR/chroot${deb}"

if [ "$failed" = 0 ]; then say "ALL PASSED"; else say "SOME CHECKS FAILED (see $log)"; fi
exit "$failed"
