#!/usr/bin/env bash
# Run a command inside a Debian chroot of one suite holding the project's Debian
# packages (docker/debian-packages.txt), from a fresh copy of this project tree.
#   usage: bash .ci/debian-root.sh <suite> <command...>   (exit status = the command's)
#   suites: trixie (Debian 13, dolfinx 0.9; .ci/debian13.sh), sid (unstable, the
#   newest dolfinx Debian has: 0.11 in December 2026; .ci/debian-sid.sh).
# Why: there is no Docker engine here, so debootstrap + chroot stands in for
# docker/Dockerfile, built from the very same package list.
# The root is cached outside the clone so that a second run takes seconds:
#   trixie: PFEM_DEBIAN13_ROOT (default /var/tmp/pfem-dolfinx-debian13);
#   others: PFEM_DEBIAN_ROOT (default /var/tmp/pfem-dolfinx-<suite>).
set -euo pipefail

[ $# -ge 2 ] || { echo "usage: bash .ci/debian-root.sh <suite> <command...>" >&2; exit 2; }
SUITE=$1; shift
case "$SUITE" in
  trixie) ROOT=${PFEM_DEBIAN13_ROOT:-/var/tmp/pfem-dolfinx-debian13} ;;
  sid|forky) ROOT=${PFEM_DEBIAN_ROOT:-/var/tmp/pfem-dolfinx-$SUITE} ;;
  *) echo "unknown suite '$SUITE' (trixie, forky or sid)" >&2; exit 2 ;;
esac
PROJECT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
ROOT=${ROOT%/}
PKGLIST=$PROJECT/docker/debian-packages.txt
STAMP=$ROOT/etc/pfem-dolfinx-packages.sha256   # hash of the installed list

log() { echo "[$SUITE] $*" >&2; }
die() { echo "[$SUITE] ERROR: $*" >&2; exit 1; }
T=$(date +%s)
phase_done() { local now; now=$(date +%s); log "TIMING $1: $((now - T)) s"; T=$now; }

[ "$(id -u)" -eq 0 ] || die "must run as root (debootstrap, mount and chroot need it)"
[ -r "$PKGLIST" ] || die "package list $PKGLIST not found"
mapfile -t PKGS < <(sed 's/#.*//' "$PKGLIST" | tr -s ' \t' '\n\n' | sed '/^$/d')
[ ${#PKGS[@]} -gt 0 ] || die "no packages listed in $PKGLIST"
HASH=$(printf '%s\n' "${PKGS[@]}" | sha256sum | cut -d' ' -f1)

# Mount points under $1, deepest (= mounted last) first.
mounts_under() { awk -v p="$1" '$2 == p || index($2, p "/") == 1 { print $2 }' /proc/mounts | tac; }
umount_all() {
  local m
  for m in $(mounts_under "$1"); do umount "$m" 2>/dev/null || umount -l "$m" || true; done
}
# rm -rf only a tree nothing is mounted in (a mounted /dev bind would be wiped).
safe_rm() {
  [ -z "$(mounts_under "$1")" ] || die "refusing to delete $1: still mounted: $(mounts_under "$1" | tr '\n' ' ')"
  rm -rf --one-file-system "$1"
}
MOUNTED=()
cleanup() { local r; for r in "${MOUNTED[@]}"; do umount_all "$r"; done; }
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

# Mirror the host already uses (first non-security Debian suite of its apt config).
host_mirror() {
  local f
  for f in /etc/apt/sources.list /etc/apt/sources.list.d/*.list; do
    [ -r "$f" ] && awk '/^[ \t]*deb[ \t]/ { for (i = 2; i < NF; i++) if ($i ~ /^[a-z+]+:\/\//) {
        if ($i !~ /security/ && $(i+1) ~ SUITE) print $i; break } }' SUITE="$SUITE_RE" "$f"
  done
  for f in /etc/apt/sources.list.d/*.sources; do
    [ -r "$f" ] && awk 'BEGIN { RS = "" } { t = u = s = ""; n = split($0, L, "\n")
        for (i = 1; i <= n; i++) { if (L[i] ~ /^#/) continue; split(L[i], W, /[ \t]+/)
          if (W[1] == "Types:") t = L[i]; if (W[1] == "URIs:") u = W[2]
          if (W[1] == "Enabled:" && W[2] == "no") t = ""
          if (W[1] == "Suites:") for (j = 2; j in W; j++) if (W[j] ~ SUITE) s = 1 }
        if (t ~ /[ \t]deb([ \t]|$)/ && s && u !~ /security/ && u != "") print u }' SUITE="$SUITE_RE" "$f"
  done
}
SUITE_RE='^(buster|bullseye|bookworm|trixie|forky|sid|oldstable|stable|testing|unstable)(-updates|-backports)?$'
MIRROR=$(host_mirror 2>/dev/null | head -n1 || true)
MIRROR=${MIRROR:-http://deb.debian.org/debian}

# Disk: a fresh root with dolfinx/PETSc/MPI/gmsh needs ~3 GB; a reused one ~1 GB.
PARENT=$(dirname "$ROOT"); mkdir -p "$PARENT"
# One run at a time per root: a second run's exit would unmount the first's /dev.
exec 9>"$ROOT.lock"; flock 9
NEED_KB=$((1024 * 1024)); [ -d "$ROOT" ] || NEED_KB=$((3 * 1024 * 1024))
AVAIL_KB=$(df -Pk "$PARENT" | awk 'NR == 2 { print $4 }')
[ "$AVAIL_KB" -ge "$NEED_KB" ] || die "not enough free disk in $PARENT: $((AVAIL_KB / 1024)) MB free, $((NEED_KB / 1024)) MB needed"

# 1. debootstrap into a temp dir, renamed only when complete: an interrupted
#    build never leaves something at $ROOT that looks finished.
if [ ! -d "$ROOT" ]; then
  for old in "$ROOT".tmp.*; do if [ -d "$old" ]; then safe_rm "$old"; fi; done
  command -v debootstrap >/dev/null || { log "installing debootstrap on the host";
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq debootstrap >/dev/null ||
      die "could not install debootstrap on the host"; }
  # bookworm's debootstrap maps trixie to its sid script; older ones (and forky) may not.
  S=/usr/share/debootstrap/scripts
  [ -e "$S/$SUITE" ] || ln -s sid "$S/$SUITE"
  TMP=$(mktemp -d "$ROOT.tmp.XXXXXX"); MOUNTED+=("$TMP"); LOG=$ROOT.debootstrap.log
  chmod 755 "$TMP"   # mktemp makes it 0700: users like _apt could not traverse "/"
  log "debootstrap $SUITE from $MIRROR into $TMP"
  debootstrap --variant=minbase "$SUITE" "$TMP" "$MIRROR" >"$LOG" 2>&1 || {
    tail -n 30 "$LOG" >&2; die "debootstrap failed (full log: $LOG)"; }
  rm -f "$LOG"
  mv "$TMP" "$ROOT"
  phase_done debootstrap
fi

# 2. Kernel file systems; tmpfs on /dev/shm because Open MPI's shared-memory
#    transport needs it. Binds are made private so nothing propagates to the host.
#    A run killed by SIGKILL (a session or CI time limit) leaves its mounts behind,
#    and sysfs then refuses a second mount ("already mounted"); the lock above says
#    no run uses them now, so they go first.
STALE=$(mounts_under "$ROOT" | tr '\n' ' ')
if [ -n "$STALE" ]; then log "unmounting what a killed run left: $STALE"; umount_all "$ROOT"; fi
[ -z "$(mounts_under "$ROOT")" ] || die "could not unmount $(mounts_under "$ROOT" | tr '\n' ' ')"
MOUNTED+=("$ROOT")
mount -t proc proc "$ROOT/proc"
mount -t sysfs sysfs "$ROOT/sys"
mount --bind /dev "$ROOT/dev" && mount --make-private "$ROOT/dev"
mount --bind /dev/pts "$ROOT/dev/pts" && mount --make-private "$ROOT/dev/pts"
mount -t tmpfs -o mode=1777,nosuid,nodev shm "$ROOT/dev/shm"
cp -L /etc/resolv.conf "$ROOT/etc/resolv.conf" 2>/dev/null || true

# 3. Packages, again whenever the list changed (stamp written only on success).
if [ "$(cat "$STAMP" 2>/dev/null)" != "$HASH" ]; then
  LOG=$ROOT.apt.log; log "apt-get install ${PKGS[*]} (log: $LOG)"
  # sid's Release file carries a Valid-Until a week ahead; a mirror (or a machine
  # clock) that is behind or ahead of it fails apt-get update. The suite is signed all
  # the same, so only the date is not checked there.
  UPDATE_OPTS=-oAcquire::Check-Valid-Until=$([ "$SUITE" = trixie ] && echo true || echo false)
  printf '#!/bin/sh\nexit 101\n' >"$ROOT/usr/sbin/policy-rc.d"; chmod +x "$ROOT/usr/sbin/policy-rc.d"
  chroot "$ROOT" /usr/bin/env -i PATH=/usr/sbin:/usr/bin:/sbin:/bin HOME=/root \
    DEBIAN_FRONTEND=noninteractive bash -c 'dpkg --configure -a && apt-get update $0 &&
      apt-get install -y --no-install-recommends -o Dpkg::Use-Pty=0 "$@" && apt-get clean' "$UPDATE_OPTS" "${PKGS[@]}" \
      >"$LOG" 2>&1 || { tail -n 40 "$LOG" >&2; die "apt-get install inside $ROOT failed (a name missing from $SUITE?)"; }
  echo "$HASH" >"$STAMP"; rm -f "$LOG"
  phase_done "apt install"
fi

# Trust the CAs the host added (e.g. a TLS-inspecting proxy in front of PyPI),
# as resolv.conf above: else pip inside fails where pip on the host works.
LCA=usr/local/share/ca-certificates
if [ -d "/$LCA" ] && [ -x "$ROOT/usr/sbin/update-ca-certificates" ] &&
   ! diff -qr "/$LCA" "$ROOT/$LCA" >/dev/null 2>&1; then
  rm -rf "${ROOT:?}/$LCA" && cp -a "/$LCA" "$ROOT/$LCA"
  chroot "$ROOT" /usr/sbin/update-ca-certificates --fresh >/dev/null 2>&1 ||
    { rm -rf "${ROOT:?}/$LCA"; die "update-ca-certificates inside $ROOT failed"; }
fi

# 4. Fresh copy of the project; the host .venv (other Python) and build junk stay out.
DEST=$ROOT/root/pfem-dolfinx
if [ -d "$DEST" ]; then safe_rm "$DEST"; fi
mkdir -p "$DEST"
tar -C "$PROJECT" --exclude=./.venv --exclude=./output --exclude=__pycache__ \
  --exclude=.pytest_cache --exclude='*.egg-info' -cf - . | tar -C "$DEST" -xf -
# The read-only shared/ beside the clone (paper, validation data) goes beside it too;
# without one, none is left from an earlier run (the demo then plots no reference, as
# on the host).
rm -rf "$ROOT/root/shared"
if [ -d "$PROJECT/../shared" ]; then cp -a "$PROJECT/../shared" "$ROOT/root/shared"; fi
phase_done "copy project"

# 5. The command, with a clean environment: Open MPI refuses root unless told.
#    Run in the background and wait: bash would hold a TERM trap until a
#    foreground child ends, so a CI timeout could not stop it; here TERM (or
#    INT, which background jobs ignore) is passed on to the command (exec'd,
#    so it is the chroot's own pid). <&0 keeps stdin, which & would drop.
chroot "$ROOT" /usr/bin/env -i OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1 \
  OMPI_MCA_btl=self,sm OMP_NUM_THREADS=1 HOME=/root LANG=C.UTF-8 CI="${CI:-}" \
  PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
  bash -lc 'cd /root/pfem-dolfinx && exec "$@"' bash "$@" <&0 &
CHILD=$!
trap 'kill -TERM "$CHILD" 2>/dev/null; wait "$CHILD" || true; exit 130' INT
trap 'kill -TERM "$CHILD" 2>/dev/null; wait "$CHILD" || true; exit 143' TERM
RC=0; wait "$CHILD" || RC=$?
phase_done run
log "command exited with status $RC"
exit "$RC"
