#!/usr/bin/env bash
# Makes the two base images the Dockerfile's FROM lines name, on a machine that
# reaches no image registry: a Debian bookworm minbase made with debootstrap,
# imported and tagged as docker.io/library/debian:bookworm-slim, and a Rust
# builder made from the same Debian plus this host's Rust toolchain, tagged as
# docker.io/library/rust:1.95-slim-bookworm. The Dockerfile stays standard: on a
# machine with Docker Hub, skip this script.
#
# Skips an image that exists already; FORCE=1 rebuilds both. Needs root,
# debootstrap and podman, and reaches only Debian's package mirror: the one
# this host's apt sources name for the suite (/etc/apt/sources.list and the
# enabled .list and .sources files of /etc/apt/sources.list.d), and likewise
# the mirror of its -security suite, written into the images' apt sources.
# DEBIAN_MIRROR and DEBIAN_SECURITY_MIRROR override them; APT_SOURCES lists
# the files read.
set -euo pipefail

SLIM=${SLIM_IMAGE:-docker.io/library/debian:bookworm-slim}
RUST=${RUST_IMAGE:-docker.io/library/rust:1.95-slim-bookworm}
SUITE=bookworm
APT_SOURCES=${APT_SOURCES:-$(ls /etc/apt/sources.list /etc/apt/sources.list.d/*.list /etc/apt/sources.list.d/*.sources 2>/dev/null || true)}

# apt_mirror SUITE: the first URI the apt sources give for `deb` lines of
# exactly that suite, in one-line (.list) or deb822 (.sources) form.
apt_mirror() {
  local want=$1 f
  for f in $APT_SOURCES; do
    [[ -f $f ]] || continue
    if [[ $f == *.sources ]]; then
      # deb822: stanzas of Types/URIs/Suites (and Enabled) fields.
      awk -v want="$want" '
        function flush() {
          if (types ~ /(^| )deb( |$)/ && enabled != "no")
            for (i = 1; i <= ns; i++) if (suites[i] == want) { print uris; found = 1; exit }
          types = ""; uris = ""; ns = 0; enabled = ""
        }
        /^[ \t]*$/ { flush(); next }
        /^Types:/ { sub(/^Types:[ \t]*/, ""); types = $0 }
        /^URIs:/ { uris = $2 }
        /^Suites:/ { ns = split(substr($0, index($0, ":") + 1), suites, " ") }
        /^Enabled:/ { enabled = tolower($2) }
        END { if (!found) flush() }
      ' "$f"
    else
      # One-line: deb [options] URI SUITE COMPONENTS...
      sed -e 's/#.*//' -e 's/\[[^]]*\]//' "$f" | awk -v want="$want" '$1 == "deb" && $3 == want { print $2 }'
    fi
  done | awk 'NR == 1'
}

MIRROR=${DEBIAN_MIRROR:-$(apt_mirror "$SUITE")}
SECURITY_MIRROR=${DEBIAN_SECURITY_MIRROR:-$(apt_mirror "$SUITE-security")}
[[ -n $MIRROR ]] || { echo "no apt source for $SUITE on this host (read: ${APT_SOURCES:-none}); set DEBIAN_MIRROR" >&2; exit 1; }
[[ -n $SECURITY_MIRROR ]] || { echo "no apt source for $SUITE-security on this host (read: ${APT_SOURCES:-none}); set DEBIAN_SECURITY_MIRROR" >&2; exit 1; }
if [[ ${1:-} == --print-mirrors ]]; then
  echo "mirror $MIRROR"
  echo "security $SECURITY_MIRROR"
  exit 0
fi
TOOLCHAIN=${TOOLCHAIN:-$(rustup toolchain list 2>/dev/null | awk '/default\)/ {print $1; exit}')}
TOOLCHAIN=${TOOLCHAIN:-stable-x86_64-unknown-linux-gnu}
RUSTUP_HOME=${RUSTUP_HOME:-$HOME/.rustup}
DEBS=${DEBOOTSTRAP_CACHE:-/var/cache/locus-debootstrap}

need() { podman image exists "$1" && [[ ${FORCE:-0} != 1 ]] && echo "have $1" && return 1; return 0; }

work=$(mktemp -d /var/tmp/locus-bootstrap.XXXXXX)
trap 'rm -rf "$work"' EXIT
mkdir -p "$DEBS"

# Trim a debootstrapped tree the way the slim images are trimmed.
trim() {
  local root=$1
  rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/cache/apt/*.bin \
    "$root"/var/lib/apt/lists/* "$root"/var/log/* "$root"/tmp/* \
    "$root"/usr/share/doc/* "$root"/usr/share/man/* "$root"/usr/share/info/* \
    "$root"/usr/share/locale/* "$root"/debootstrap
  # What debian:*-slim sets so later apt-get installs stay trimmed too.
  cat >"$root/etc/dpkg/dpkg.cfg.d/docker-slim" <<'CFG'
path-exclude /usr/share/doc/*
path-include /usr/share/doc/*/copyright
path-exclude /usr/share/man/*
path-exclude /usr/share/info/*
path-exclude /usr/share/locale/*
CFG
  printf 'APT::Install-Recommends "false";\n' >"$root/etc/apt/apt.conf.d/docker-no-recommends"
  # apt sources as in the official image, from this host's mirrors.
  printf 'deb %s %s main\ndeb %s %s-updates main\ndeb %s %s-security main\n' \
    "$MIRROR" "$SUITE" "$MIRROR" "$SUITE" "$SECURITY_MIRROR" "$SUITE" >"$root/etc/apt/sources.list"
}

strap() { # strap DIR [packages,...]
  local include=()
  [[ -n ${2:-} ]] && include=(--include="$2")
  echo "== debootstrap $SUITE into $1 ${2:+(+ $2)}"
  debootstrap --variant=minbase "${include[@]}" --cache-dir="$DEBS" "$SUITE" "$1" "$MIRROR" >"$1.log" 2>&1 ||
    { tail -30 "$1.log"; exit 1; }
}

if need "$SLIM"; then
  strap "$work/slim"
  trim "$work/slim"
  tar -C "$work/slim" --numeric-owner -c . |
    podman import --change 'CMD ["bash"]' --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' - "$SLIM" >/dev/null
  echo "made $SLIM"
fi

if need "$RUST"; then
  src="$RUSTUP_HOME/toolchains/$TOOLCHAIN"
  [[ -x $src/bin/cargo && -x $src/bin/rustc ]] || { echo "no Rust toolchain at $src" >&2; exit 1; }
  ver=$("$src/bin/rustc" --version | awk '{print $2}')
  # What rust:*-slim-bookworm has: gcc and libc6-dev to link, ca-certificates.
  strap "$work/rust" ca-certificates,gcc,libc6-dev
  # The host trusts an intercepting HTTPS proxy through extra CA certificates;
  # the builder's cargo must trust them too. Copied into the image, not mounted.
  mkdir -p "$work/rust/usr/local/share/ca-certificates"
  n=0
  for crt in /usr/local/share/ca-certificates/*.crt /usr/local/share/ca-certificates/*/*.crt; do
    [[ -f $crt ]] || continue
    cp "$crt" "$work/rust/usr/local/share/ca-certificates/host-$(basename "$crt")"
    n=$((n + 1))
  done
  if ((n == 0)) && [[ -n ${SSL_CERT_FILE:-} && -f $SSL_CERT_FILE ]]; then
    cp "$SSL_CERT_FILE" "$work/rust/usr/local/share/ca-certificates/host-bundle.crt"
    n=1
  fi
  chroot "$work/rust" update-ca-certificates >/dev/null
  echo "   $n host CA file(s) added to the builder's trust store"
  # Only what `cargo build` needs: cargo, rustc, rustdoc and the libraries
  # (rustc_driver, LLVM, the std rlibs and rust-lld). No docs, no sources,
  # no clippy/rustfmt, no rustup.
  dst="$work/rust/usr/local/rustup/toolchains/$TOOLCHAIN"
  mkdir -p "$dst/bin" "$work/rust/usr/local/cargo/bin"
  cp -a "$src/bin/cargo" "$src/bin/rustc" "$src/bin/rustdoc" "$dst/bin/"
  cp -a "$src/lib" "$dst/"
  for b in cargo rustc rustdoc; do ln -s "../../rustup/toolchains/$TOOLCHAIN/bin/$b" "$work/rust/usr/local/cargo/bin/$b"; done
  trim "$work/rust"
  tar -C "$work/rust" --numeric-owner -c . |
    podman import \
      --change 'CMD ["bash"]' \
      --change 'ENV RUSTUP_HOME=/usr/local/rustup' \
      --change 'ENV CARGO_HOME=/usr/local/cargo' \
      --change "ENV RUST_VERSION=$ver" \
      --change 'ENV PATH=/usr/local/cargo/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
      - "$RUST" >/dev/null
  echo "made $RUST (rustc $ver)"
fi

podman images --format '{{.Repository}}:{{.Tag}} {{.Size}}' | grep -E "^($SLIM|$RUST) " || true
