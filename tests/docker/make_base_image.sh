#!/usr/bin/env bash
# Make a local stand-in for the public `python:3.11-slim` image, for machines that run a Docker
# engine but cannot pull from any container registry. See tests/docker/README.md.
#
#   tests/docker/make_base_image.sh            # no-op if the image already exists
#   tests/docker/make_base_image.sh --force    # rebuild it (the old image is replaced)
#
# Environment (all optional):
#   ARL_BASE_IMAGE      image to create              (default: python:3.11-slim)
#   ARL_DEBIAN_SUITE    Debian release to bootstrap  (default: bookworm, whose python3 is 3.11)
#   ARL_DEBIAN_MIRROR   Debian mirror URL            (default: read from this machine's apt sources)
#   ARL_DEBIAN_SECURITY_MIRROR  security mirror URL  (default: read from apt sources; none = skip)
#   TMPDIR              where the root is built      (default: /var/tmp)
#
# Needs: root, a reachable Docker engine, a reachable Debian mirror (debootstrap is installed with
# apt-get if missing).
set -euo pipefail

IMAGE="${ARL_BASE_IMAGE:-python:3.11-slim}"
SUITE="${ARL_DEBIAN_SUITE:-bookworm}"
PY_MAJMIN="3.11"
WORK_PARENT="${TMPDIR:-/var/tmp}"
WORK_PREFIX="arl-base-image."
LOCK_FILE="/run/lock/arl-make-base-image.lock"
LABEL="org.arl.base-image=debootstrap-stand-in"
# What a user of python:3.11-slim expects besides Python itself (the official image installs
# ca-certificates, netbase and tzdata); adduser because Dockerfiles commonly create users with it.
PACKAGES=(python3 python3-venv python3-pip ca-certificates netbase tzdata adduser)

# Messages go to fd 8, a copy of the original stderr, so that they stay visible even from a trap
# that fires while a command's output is redirected into a log.
exec 8>&2
log() { printf '[make_base_image] %s\n' "$*" >&8; }
die() { printf '[make_base_image] ERROR: %s\n' "$*" >&8; exit 1; }

FORCE=0
for arg in "$@"; do
    case "$arg" in
        --force) FORCE=1 ;;
        -h|--help) sed -n '2,16p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) die "unknown argument: $arg (try --help)" ;;
    esac
done

command -v docker >/dev/null 2>&1 || die "the 'docker' command is not installed or not on PATH"
docker info >/dev/null 2>&1 \
    || die "cannot reach the Docker engine ('docker info' failed): is dockerd running, and may $(id -un) use it?"

if [[ $FORCE -eq 0 ]] && docker image inspect "$IMAGE" >/dev/null 2>&1; then
    log "image $IMAGE already exists; nothing to do (use --force to rebuild)"
    exit 0
fi

[[ $EUID -eq 0 ]] || die "building the stand-in needs root (debootstrap and chroot); run it as root"
for tool in apt-get chroot tar mount umount flock; do
    command -v "$tool" >/dev/null 2>&1 || die "'$tool' is not installed; this script needs a Debian-like host"
done

START=$(date +%s)

# ---- one run at a time; clean what an interrupted run left behind --------------------------------
mkdir -p "$(dirname "$LOCK_FILE")"
exec 9>"$LOCK_FILE"
flock -n 9 || { log "another run holds $LOCK_FILE; waiting for it"; flock 9; }
# The run we waited for may have made the image.
if [[ $FORCE -eq 0 ]] && docker image inspect "$IMAGE" >/dev/null 2>&1; then
    log "image $IMAGE now exists; nothing to do"
    exit 0
fi

# Unmount everything below a directory (deepest first) so that removing it never reaches the host.
unmount_below() {
    local dir mnt
    dir=$(realpath -m "$1")
    # /proc/self/mounts escapes spaces as \040; our paths have none.
    while read -r mnt; do
        umount -l "$mnt" 2>/dev/null || true
    done < <(awk -v d="$dir/" 'index($2, d) == 1 { print $2 }' /proc/self/mounts | sort -r)
    if awk -v d="$dir/" 'index($2, d) == 1 { found = 1 } END { exit !found }' /proc/self/mounts; then
        return 1
    fi
}

remove_work_dir() {
    local dir=$1
    [[ -d $dir ]] || return 0
    if ! unmount_below "$dir"; then
        log "WARNING: something is still mounted below $dir; leaving it in place"
        return 0
    fi
    rm -rf --one-file-system -- "$dir"
}

shopt -s nullglob
for stale in "$WORK_PARENT/$WORK_PREFIX"*; do
    log "removing what an interrupted run left: $stale"
    remove_work_dir "$stale"
done
for stale in $(docker image ls --filter "reference=arl-base-image-tmp" --format '{{.Repository}}:{{.Tag}}'); do
    docker image rm "$stale" >/dev/null 2>&1 || true
done
shopt -u nullglob

mkdir -p "$WORK_PARENT"
WORK=$(mktemp -d "$WORK_PARENT/${WORK_PREFIX}XXXXXX")
ROOT="$WORK/root"
TMP_TAG="arl-base-image-tmp:$$"
cleanup() {
    local rc=$?
    trap - EXIT INT TERM
    remove_work_dir "$WORK"
    docker image rm "$TMP_TAG" >/dev/null 2>&1 || true
    [[ $rc -eq 0 ]] || log "failed (exit $rc); the temporary root was removed"
    exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

# ---- find the Debian mirror in this machine's apt sources -----------------------------------------
# Prints "URI SUITE" for every enabled `deb` entry, from one-line (*.list) and deb822 (*.sources) files.
apt_source_entries() {
    local f
    for f in /etc/apt/sources.list /etc/apt/sources.list.d/*.list; do
        [[ -r $f ]] || continue
        awk '
            { sub(/#.*/, "") }
            $1 != "deb" { next }
            {
                i = 2
                if ($i ~ /^\[/) { while (i <= NF && $i !~ /\]$/) i++; i++ }   # skip [options]
                if (i + 1 <= NF) print $i, $(i + 1)
            }' "$f"
    done
    for f in /etc/apt/sources.list.d/*.sources; do
        [[ -r $f ]] || continue
        awk '
            function flush(   n, m, i, j, u, s, isdeb) {
                isdeb = (" " types " ") ~ / deb /
                if (isdeb && tolower(enabled) != "no") {
                    n = split(uris, u, " "); m = split(suites, s, " ")
                    for (i = 1; i <= n; i++) for (j = 1; j <= m; j++) print u[i], s[j]
                }
                types = uris = suites = ""; enabled = "yes"; field = ""
            }
            BEGIN { enabled = "yes" }
            /^[ \t]*#/ { next }
            /^[ \t]*$/ { flush(); next }
            /^[ \t]/ {                                   # continuation of a multi-line field
                if (field == "uris") uris = uris " " $0
                else if (field == "suites") suites = suites " " $0
                next
            }
            {
                key = tolower($0); sub(/:.*/, "", key)
                val = $0; sub(/^[^:]*:[ \t]*/, "", val)
                field = key
                if (key == "types") types = val
                else if (key == "uris") uris = val
                else if (key == "suites") suites = val
                else if (key == "enabled") enabled = val
            }
            END { flush() }' "$f"
    done
}

ENTRIES=$(apt_source_entries | sed 's#/*[[:space:]]# #' | awk '!seen[$0]++')
HOST_CODENAME=$(. /etc/os-release 2>/dev/null && echo "${VERSION_CODENAME:-}")

MIRROR="${ARL_DEBIAN_MIRROR:-}"
if [[ -z $MIRROR ]]; then
    # Prefer an entry for the suite we bootstrap, then one for the host's own release; never a
    # security/updates/backports archive.
    for want in "$SUITE" "$HOST_CODENAME"; do
        [[ -n $want ]] || continue
        MIRROR=$(awk -v s="$want" '$2 == s && $1 !~ /security/ { print $1; exit }' <<<"$ENTRIES")
        [[ -z $MIRROR ]] || break
    done
fi
[[ -n $MIRROR ]] || die "no Debian mirror found in /etc/apt/sources.list{,.d/*.list,.d/*.sources} \
(looked for a 'deb' entry for suite '$SUITE' or '$HOST_CODENAME'); set ARL_DEBIAN_MIRROR=<url>"
MIRROR="${MIRROR%/}"

SECURITY_MIRROR="${ARL_DEBIAN_SECURITY_MIRROR-}"
if [[ -z ${ARL_DEBIAN_SECURITY_MIRROR+set} ]]; then
    for want in "$SUITE" "$HOST_CODENAME"; do
        [[ -n $want ]] || continue
        SECURITY_MIRROR=$(awk -v s="$want-security" '$2 == s { print $1; exit }' <<<"$ENTRIES")
        [[ -z $SECURITY_MIRROR ]] || break
    done
fi
SECURITY_MIRROR="${SECURITY_MIRROR%/}"
log "Debian $SUITE from $MIRROR${SECURITY_MIRROR:+ (security: $SECURITY_MIRROR)}"

# ---- debootstrap -----------------------------------------------------------------------------------
if ! command -v debootstrap >/dev/null 2>&1; then
    log "installing debootstrap with apt-get"
    export DEBIAN_FRONTEND=noninteractive
    if ! apt-cache show debootstrap >/dev/null 2>&1 || [[ -z $(apt-cache policy debootstrap | awk '/Candidate:/ && $2 != "(none)"') ]]; then
        apt-get update -qq || die "apt-get update failed; is the Debian mirror reachable?"
    fi
    apt-get install -y -qq --no-install-recommends debootstrap >/dev/null 2>&1 \
        || die "could not install debootstrap with apt-get"
fi

KEYRING=/usr/share/keyrings/debian-archive-keyring.gpg
KEYRING_ARGS=()
if [[ -r $KEYRING ]]; then
    KEYRING_ARGS=(--keyring="$KEYRING")
else
    log "WARNING: $KEYRING not found; debootstrap falls back to its own default keyring"
fi

log "debootstrap --variant=minbase $SUITE (a few minutes)"
mkdir -p "$ROOT"
if ! debootstrap --variant=minbase "${KEYRING_ARGS[@]}" "$SUITE" "$ROOT" "$MIRROR" \
        >"$WORK/debootstrap.log" 2>&1; then
    tail -n 30 "$WORK/debootstrap.log" >&2 || true
    [[ -r $ROOT/debootstrap/debootstrap.log ]] && tail -n 30 "$ROOT/debootstrap/debootstrap.log" >&2
    die "debootstrap failed (mirror $MIRROR, suite $SUITE)"
fi

# ---- configure the root -----------------------------------------------------------------------------
in_root() { chroot "$ROOT" /usr/bin/env -i PATH=/usr/sbin:/usr/bin:/sbin:/bin LANG=C.UTF-8 \
    DEBIAN_FRONTEND=noninteractive "$@"; }

mount -t proc proc "$ROOT/proc"
cp /etc/resolv.conf "$ROOT/etc/resolv.conf"
printf '#!/bin/sh\nexit 101\n' >"$ROOT/usr/sbin/policy-rc.d"   # start no services in the chroot
chmod 755 "$ROOT/usr/sbin/policy-rc.d"

# apt sources inside the image: the same mirror, with updates and (if known) security.
rm -f "$ROOT/etc/apt/sources.list"
{
    printf 'Types: deb\nURIs: %s\nSuites: %s %s-updates\nComponents: main\n' "$MIRROR" "$SUITE" "$SUITE"
    printf 'Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg\n'
    if [[ -n $SECURITY_MIRROR ]]; then
        printf '\nTypes: deb\nURIs: %s\nSuites: %s-security\nComponents: main\n' "$SECURITY_MIRROR" "$SUITE"
        printf 'Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg\n'
    fi
} >"$ROOT/etc/apt/sources.list.d/debian.sources"

# apt settings this machine needs to reach its mirror (e.g. a snapshot's expired Valid-Until, or a
# proxy) are carried into the image so that `apt-get update` works in Dockerfiles here too.
HOST_APT_CONF=$(apt-config dump 2>/dev/null | grep -E '^Acquire::(Check-Valid-Until|Check-Date|https?::Proxy) ' || true)
if [[ -n $HOST_APT_CONF ]]; then
    printf '// Copied from the host by tests/docker/make_base_image.sh\n%s\n' "$HOST_APT_CONF" \
        >"$ROOT/etc/apt/apt.conf.d/90arl-host"
fi

# Slim, like the official Debian images: no docs, man pages or translations; delete .debs after use.
cat >"$ROOT/etc/dpkg/dpkg.cfg.d/docker" <<'EOF'
path-exclude /usr/share/doc/*
path-include /usr/share/doc/*/copyright
path-exclude /usr/share/man/*
path-exclude /usr/share/groff/*
path-exclude /usr/share/info/*
path-exclude /usr/share/lintian/*
path-exclude /usr/share/linda/*
path-exclude /usr/share/locale/*
path-include /usr/share/locale/locale.alias
EOF
# The official image's Python is not "externally managed": `pip install` as root just works.
echo "path-exclude /usr/lib/python$PY_MAJMIN/EXTERNALLY-MANAGED" >>"$ROOT/etc/dpkg/dpkg.cfg.d/docker"
cat >"$ROOT/etc/apt/apt.conf.d/docker-clean" <<'EOF'
DPkg::Post-Invoke { "rm -f /var/cache/apt/archives/*.deb /var/cache/apt/archives/partial/*.deb /var/cache/apt/*.bin || true"; };
APT::Update::Post-Invoke { "rm -f /var/cache/apt/archives/*.deb /var/cache/apt/archives/partial/*.deb /var/cache/apt/*.bin || true"; };
Dir::Cache::pkgcache "";
Dir::Cache::srcpkgcache "";
EOF
echo 'Acquire::Languages "none";' >"$ROOT/etc/apt/apt.conf.d/docker-no-languages"

# TLS: trust what this machine trusts beyond Debian's bundle (e.g. a local CA that intercepts
# HTTPS), so pip can reach PyPI from inside `docker build` here.
EXTRA_CAS=(/usr/local/share/ca-certificates/*.crt)
[[ -e ${EXTRA_CAS[0]} ]] || EXTRA_CAS=()

log "apt-get install ${PACKAGES[*]}"
APT_LOG="$WORK/apt.log"
run_logged() {   # keep apt's chatter in a log; show its end if the step fails
    "$@" >>"$APT_LOG" 2>&1 && return 0
    tail -n 30 "$APT_LOG" >&8 || true
    return 1
}
run_logged in_root apt-get update || die "apt-get update inside the new root failed (mirror $MIRROR)"
run_logged in_root apt-get -y -o Dpkg::Use-Pty=0 dist-upgrade || die "apt-get dist-upgrade inside the new root failed"
run_logged in_root apt-get install -y -o Dpkg::Use-Pty=0 --no-install-recommends "${PACKAGES[@]}" \
    || die "apt-get install ${PACKAGES[*]} inside the new root failed"
if [[ ${#EXTRA_CAS[@]} -gt 0 ]]; then
    mkdir -p "$ROOT/usr/local/share/ca-certificates"
    cp "${EXTRA_CAS[@]}" "$ROOT/usr/local/share/ca-certificates/"
    run_logged in_root update-ca-certificates || die "update-ca-certificates inside the new root failed"
    log "added this machine's CA certificates: ${EXTRA_CAS[*]##*/}"
fi
in_root apt-get clean

PY_VERSION=$(in_root python3 -c 'import platform; print(platform.python_version())')
[[ $PY_VERSION == "$PY_MAJMIN".* ]] || die "Debian $SUITE ships Python $PY_VERSION, not $PY_MAJMIN (set ARL_DEBIAN_SUITE)"

# ---- look like the official image where Dockerfiles depend on it -----------------------------------
# /usr/local/bin/python{,3,3.11}; pip{,3,3.11} as wrappers (a `pip install -U pip` then writes its own
# scripts here instead of following a symlink into /usr/bin).
for name in python python3 "python$PY_MAJMIN"; do
    ln -sfn "/usr/bin/python$PY_MAJMIN" "$ROOT/usr/local/bin/$name"
done
for name in pip pip3 "pip$PY_MAJMIN"; do
    printf '#!/bin/sh\nexec /usr/local/bin/python3 -m pip "$@"\n' >"$ROOT/usr/local/bin/$name"
    chmod 755 "$ROOT/usr/local/bin/$name"
done
# The official image installs into /usr/local/lib/python3.11/site-packages (multi-stage Dockerfiles
# COPY that folder); Debian's Python uses .../dist-packages. Make both names one folder.
LOCAL_LIB="$ROOT/usr/local/lib/python$PY_MAJMIN"
mkdir -p "$LOCAL_LIB/site-packages"
if [[ -d $LOCAL_LIB/dist-packages && ! -L $LOCAL_LIB/dist-packages ]]; then
    cp -a "$LOCAL_LIB/dist-packages/." "$LOCAL_LIB/site-packages/"
    rm -rf "$LOCAL_LIB/dist-packages"
fi
ln -sfn site-packages "$LOCAL_LIB/dist-packages"
rm -f "$ROOT/usr/lib/python$PY_MAJMIN/EXTERNALLY-MANAGED"
# pip here must use the system trust store (it holds the machine's extra CAs), also inside venvs
# and after a `pip install -U pip` brings its own certifi.
printf '[global]\ncert = /etc/ssl/certs/ca-certificates.crt\n' >"$ROOT/etc/pip.conf"

# ---- trim and import -------------------------------------------------------------------------------
umount "$ROOT/proc"
rm -f "$ROOT/usr/sbin/policy-rc.d"
: >"$ROOT/etc/resolv.conf"          # Docker provides it at run time
: >"$ROOT/etc/hostname"
rm -rf "$ROOT/var/lib/apt/lists/"* "$ROOT/var/cache/apt/"* "$ROOT/var/cache/debconf/"*-old \
    "$ROOT/var/log/"*.log "$ROOT/var/log/apt/"* "$ROOT/debootstrap" "$ROOT/tmp/"* "$ROOT/root/.cache"
find "$ROOT/usr/share/doc" -mindepth 1 -not -name copyright -not -type d -delete 2>/dev/null || true
find "$ROOT/usr/share/doc" -mindepth 1 -type d -empty -delete 2>/dev/null || true
rm -rf "$ROOT/usr/share/man/"* "$ROOT/usr/share/info/"* "$ROOT/usr/share/lintian/"* "$ROOT/usr/share/groff/"*
find "$ROOT/usr/share/locale" -mindepth 1 -maxdepth 1 -not -name locale.alias -exec rm -rf {} + 2>/dev/null || true

log "docker import as $IMAGE (Python $PY_VERSION)"
CHANGES=(
    --change "ENV PATH=/usr/local/bin:/usr/local/sbin:/usr/sbin:/usr/bin:/sbin:/bin"
    --change "ENV LANG=C.UTF-8"
    --change "ENV PYTHON_VERSION=$PY_VERSION"
    --change "LABEL $LABEL org.arl.base-image.debian=$SUITE"
    --change 'CMD ["python3"]'
)
tar --numeric-owner -C "$ROOT" -c . \
    | docker import "${CHANGES[@]}" --message "arl stand-in for $IMAGE (debootstrap $SUITE)" - "$TMP_TAG" >/dev/null \
    || die "docker import failed"

# Check it before it takes the real name, so a broken import never looks like a usable image.
docker run --rm --network none "$TMP_TAG" sh -ec "
    python -c 'import sys, ssl, sqlite3, venv; assert sys.version_info[:2] == (${PY_MAJMIN/./, })'
    python3 --version >/dev/null; pip --version >/dev/null
    python -m venv /tmp/v && /tmp/v/bin/python -m pip --version >/dev/null
" || die "the imported image failed its smoke test (python, pip, venv)"

OLD_ID=$(docker image inspect --format '{{.Id}}' "$IMAGE" 2>/dev/null || true)
docker tag "$TMP_TAG" "$IMAGE"
docker image rm "$TMP_TAG" >/dev/null
NEW_ID=$(docker image inspect --format '{{.Id}}' "$IMAGE")
if [[ -n $OLD_ID && $OLD_ID != "$NEW_ID" ]]; then   # --force: drop the replaced image if unused
    docker image rm "$OLD_ID" >/dev/null 2>&1 || log "kept the replaced image $OLD_ID (still in use)"
fi

SIZE=$(docker image inspect --format '{{.Size}}' "$IMAGE")
log "made $IMAGE ($(( SIZE / 1000000 )) MB, Python $PY_VERSION, Debian $SUITE) in $(( $(date +%s) - START )) s"
