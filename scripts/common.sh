# Shell helpers of the scripts in this folder (sourced, not run).

# outside_repo NAME PATH REPO: print PATH made absolute, or exit 2 when it lies inside REPO (run folders, stages and
# other generated outputs never go into the repository).
outside_repo() {
  local abs
  abs=$(realpath -m "$2")
  case "$abs/" in
    "$3"/*) echo "$1=$2 is inside the repository; put it elsewhere" >&2; exit 2 ;;
  esac
  echo "$abs"
}
