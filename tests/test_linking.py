"""The bridge links the libcasadi that Python's casadi loads; the runtime needs no Pinocchio."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path


def test_bridge_shares_pythons_libcasadi():
    code = (
        "import casadi, oscarm.symbolic._bridge as b, os\n"
        "maps = [l.split()[-1] for l in open('/proc/self/maps') if 'libcasadi.so' in l]\n"
        "print('\\n'.join(sorted(set(maps))))\n"
        "print(os.path.dirname(casadi.__file__))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    *libs, casadi_dir = out
    assert len(libs) == 1, libs
    assert Path(libs[0]).resolve().parent == Path(casadi_dir).resolve()


def test_runtime_imports_neither_pinocchio_nor_casadi(tmp_path):
    import oscarm

    model = oscarm.compile_model()
    code = (
        "import sys, numpy as np\n"
        "from oscarm.runtime import load\n"
        f"m = load({str(model.folder)!r})\n"
        "print(m.M(np.array([0.0, 0.5, 0.5]))[0, 0])\n"
        "print(any(k.split('.')[0] in ('pinocchio', 'casadi') for k in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ}).stdout.split()
    assert float(out[0]) == model.M([0.0, 0.5, 0.5])[0, 0]
    assert out[1] == "False"
