#!/usr/bin/env bash
# make with a project or build folder whose path holds spaces: Make cannot name such files as targets,
# so the folders are reached through links without spaces under build/.links/ and make runs on those.
#   tools/linked-make.sh ROOT PROJECT_DIR BUILD_DIR(or empty) make-command goal...
set -euo pipefail
root=$1 project=$2 build=$3
shift 3
links="$root/build/.links"
mkdir -p "$links"
link() {  # a stable link name per folder: its path's checksum
    local sum
    sum=$(printf '%s' "$1" | cksum | cut -d' ' -f1)
    ln -sfn "$1" "$links/$2-$sum"
    printf '%s' "$links/$2-$sum"
}
if ! project_abs=$(cd "$project" 2>/dev/null && pwd); then
    echo "error: $project: the project folder does not exist" >&2
    exit 2
fi
name=$(basename "$project_abs" | LC_ALL=C tr -c 'A-Za-z0-9._-' '_')
[ -n "$build" ] || build="$root/build/$name"
mkdir -p "$build"
build_abs=$(cd "$build" && pwd)
exec "$@" PROJECT="$name" PROJECT_DIR="$(link "$project_abs" project)" BUILD_DIR="$(link "$build_abs" build)"
