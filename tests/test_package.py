import subprocess
import sys

import pytest


def test_import_is_light():
    code = (
        "import sys, torchocc\n"
        "heavy = [m for m in ('pyrender', 'OpenGL', 'OpenEXR', 'embreex', 'trimesh', 'mitsuba') if m in sys.modules]\n"
        "print(','.join(heavy))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


@pytest.mark.parametrize(
    "module,call,extra",
    [
        ("OpenEXR", "import numpy as np; torchocc.io.write_exr('x.exr', {'Z': np.ones((2,2), np.float32)})", "exr"),
        ("pyrender", "torchocc.scenes.render('plane', 8, 8)", "render"),
    ],
)
def test_missing_extra_names_the_extra(module, call, extra):
    code = (
        f"import sys; sys.modules[{module!r}] = None\n"
        "import torchocc\n"
        "try:\n"
        f"    {call}\n"
        "except ImportError as e:\n"
        "    print('IMPORTERROR', e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert "IMPORTERROR" in out.stdout, out.stdout + out.stderr
    assert f"'{extra}' extra" in out.stdout


def test_public_surface():
    import torchocc

    for name in ("gtao", "GTAO", "GBuffer", "camera", "io", "scenes", "reference"):
        assert getattr(torchocc, name) is not None
