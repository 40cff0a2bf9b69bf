# Sourced by tools/check_wheel.sh (and its test): make_check_venv PY DIR makes a fresh venv at DIR
# that sees PY's installed packages (torch, numpy, ...) but nothing else, offline.
#
# `python -m venv --system-site-packages` is not enough: run by a virtual environment's python it
# links the venv to the *base* interpreter (sys.base_prefix), whose site-packages lack what the
# calling venv installed. So the new venv has no system site-packages, and a .pth file appends
# PY's own site-packages directories to its sys.path (after the venv's own, so a wheel installed
# into the venv shadows any riskmm PY has).
make_check_venv() {
    local py=$1 dir=$2
    "$py" -m venv --without-pip "$dir"
    local site
    site=$("$dir/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
    "$py" - "$site/_riskmm_caller_site.pth" <<'PY'
import site
import sys

paths = [p for p in site.getsitepackages() if p]
user = site.getusersitepackages() if site.ENABLE_USER_SITE else None
if user:
    paths.append(user)
with open(sys.argv[1], "w") as f:
    f.write("\n".join(paths) + "\n")
PY
}
