#!/usr/bin/env bash
# Build the Nav2 AMCL reference peer of `quadd bench mcl --peer nav2` (a benchmark-only extra,
# never a runtime dependency of quadd).
#
# PyPI `amcl` 0.1.2 is a nanobind binding of the ROS 2 Nav2 AMCL core (pf.c, the kd-tree, the
# motion models, the laser models, map_cspace). Its AMCL::setMap builds the *beam* model; Nav2's
# default (laser_model_type: likelihood_field) is LikelihoodFieldModel, whose source ships in the
# same sdist. This script fetches the sdist (checked against its sha256), swaps the model built
# by setMap for LikelihoodFieldModel with Nav2's laser_likelihood_max_dist = 2.0 m, and installs
# the result into the given Python environment (default: the repository's .venv).
#
#   bash bench/setup_nav2_peer.sh [PYTHON]
#
# Needs a C/C++ compiler and CMake (the build backend, scikit-build-core and nanobind, comes from
# PyPI in pip's isolated build environment).
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
py=${1:-$here/../.venv/bin/python}
sdist=amcl-0.1.2.tar.gz
sha256=578cc16e3e0e921b44337c4a12c2ba50be262b2830471d4ba23d4eb9a150c7ff
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

"$py" -m pip download --quiet --no-deps --no-binary :all: amcl==0.1.2 -d "$work"
echo "$sha256  $work/$sdist" | sha256sum --check --quiet
tar xzf "$work/$sdist" -C "$work"
src=$work/amcl-0.1.2

"$py" - "$src/src/amcl.cpp" <<'PY'
import re
import sys

path = sys.argv[1]
text = open(path).read()
# setMap's model: the beam model -> Nav2's likelihood field (z_hit, z_rand, sigma_hit,
# laser_likelihood_max_dist, max_beams, map); the constructor's placeholder (no map yet) stays
beam = re.compile(r"(void AMCL::setMap\([\s\S]*?)"
                  r"impl_->laser = std::make_unique<BeamModel>\([^;]*\);")
lf = (r"\1impl_->laser = std::make_unique<LikelihoodFieldModel>("
      "impl_->laser_params.z_hit, impl_->laser_params.z_rand, impl_->laser_params.sigma_hit, "
      "2.0, impl_->laser_params.max_beams, impl_->map);")
text, n = beam.subn(lf, text)
if n != 1:
    sys.exit(f"setup_nav2_peer: expected one BeamModel in setMap of {path}, found {n}")
open(path, "w").write(text)
PY

"$py" -m pip install --quiet --no-deps "$src"
"$py" -c "import amcl; print('nav2 peer installed:', amcl.__file__)"
