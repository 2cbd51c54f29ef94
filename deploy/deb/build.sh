#!/usr/bin/env bash
# Builds the Debian package of tetherloc from an already built binary, with dpkg-deb
# alone (no cargo-deb, no debhelper: both would need more than the registries CI has).
#
#   bash deploy/deb/build.sh [--binary PATH] [--arch DEB_ARCH] [--out DIR]
#
# --binary  the tetherloc executable (default: target/release/tetherloc; for aarch64:
#           target/aarch64-unknown-linux-gnu/release/tetherloc with --arch arm64)
# --arch    Debian architecture of that binary (default: this machine's, from dpkg)
# --out     where the .deb goes (default: target/debian)
#
# Prints the path of target/debian/tetherloc_<version>_<arch>.deb. Contents: docs/deploy.md.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
binary="$repo/target/release/tetherloc"
arch=""
out="$repo/target/debian"
while [ $# -gt 0 ]; do
    case "$1" in
        --binary) binary="${2:?--binary needs a path}"; shift 2 ;;
        --arch) arch="${2:?--arch needs a Debian architecture}"; shift 2 ;;
        --out) out="${2:?--out needs a directory}"; shift 2 ;;
        *) echo "build.sh: unknown argument: $1" >&2; exit 2 ;;
    esac
done
if ! command -v dpkg-deb >/dev/null 2>&1; then
    echo "build.sh: dpkg-deb not found (it is in the dpkg package of Debian and Ubuntu)" >&2
    exit 1
fi
if [ ! -x "$binary" ]; then
    echo "build.sh: no executable at $binary (run cargo build --release first, or pass --binary)" >&2
    exit 1
fi
if [ -z "$arch" ]; then
    arch="$(dpkg --print-architecture)"
fi
version="$(sed -n 's/^version *= *"\(.*\)"/\1/p' "$repo/Cargo.toml" | head -n 1)"
if [ -z "$version" ]; then
    echo "build.sh: no version in $repo/Cargo.toml" >&2
    exit 1
fi

mkdir -p "$out"
root="$(mktemp -d "$out/pkgroot.XXXXXX")"
trap 'rm -rf "$root"' EXIT
# mktemp makes it 0700; the archive's ./ entry must be an ordinary 0755 directory.
chmod 0755 "$root"

install -D -m 0755 "$binary" "$root/usr/bin/tetherloc"
install -D -m 0644 "$repo/deploy/tetherloc.service" "$root/usr/lib/systemd/system/tetherloc.service"
install -D -m 0644 "$repo/config.toml" "$root/etc/tetherloc/config.toml"
install -D -m 0644 "$here/60-tetherloc-i2c.rules" "$root/usr/lib/udev/rules.d/60-tetherloc-i2c.rules"
doc="$root/usr/share/doc/tetherloc"
install -D -m 0644 "$repo/README.md" "$doc/README.md"
install -D -m 0644 "$repo/docs/deploy.md" "$doc/deploy.md"
install -D -m 0644 "$repo/docs/px4.md" "$doc/px4.md"
install -D -m 0644 "$repo/deploy/px4-tether.params" "$doc/px4-tether.params"
install -D -m 0644 "$here/copyright" "$doc/copyright"

install -d -m 0755 "$root/DEBIAN"
for s in postinst prerm postrm; do
    install -m 0755 "$here/$s" "$root/DEBIAN/$s"
done
echo /etc/tetherloc/config.toml > "$root/DEBIAN/conffiles"
installed_kib="$(du -k -s --exclude=DEBIAN "$root" | cut -f 1)"
# The shared libraries the binary needs, from its own version references: the newest
# GLIBC_2.x symbol version (it does not start on an older glibc) and libgcc_s (Rust's
# unwinder). A static binary needs neither.
glibc="$(LC_ALL=C grep -ao 'GLIBC_2\.[0-9][0-9.]*' "$binary" | sed 's/^GLIBC_//' | sort -uV | tail -n 1 || true)"
depends=""
if [ -n "$glibc" ]; then
    depends="libc6 (>= $glibc), "
fi
if LC_ALL=C grep -aq 'libgcc_s\.so\.1' "$binary"; then
    depends="${depends}libgcc-s1 | libgcc1, "
fi
sed -e "s/@VERSION@/$version/" -e "s/@ARCH@/$arch/" -e "s/@SIZE@/$installed_kib/" \
    -e "s/@DEPENDS@/$depends/" "$here/control.in" > "$root/DEBIAN/control"

deb="$out/tetherloc_${version}_${arch}.deb"
dpkg-deb --root-owner-group -Zxz --build "$root" "$deb" >/dev/null
echo "$deb"
