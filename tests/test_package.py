import subprocess
import sys

import pytest


def test_import_is_light():
    code = (
        "import sys, torchocc\n"
        "heavy = [m for m in ('pyrender', 'OpenGL', 'OpenEXR', 'embreex', 'trimesh', 'mitsuba', 'flip_evaluator', 'matplotlib') if m in sys.modules]\n"
        "print(','.join(heavy))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_the_command_line_help_imports_no_torch():
    """``torchocc --help`` (and every subcommand's) builds its parser without torch, kornia or numpy:
    the package's names load on first use."""
    code = ("import sys, contextlib, io, torchocc.cli as c\n"
            "for argv in (['--help'], ['run', '--help'], ['inspect', '--help']):\n"
            "    with contextlib.redirect_stdout(io.StringIO()):\n"
            "        try:\n"
            "            c.build_parser().parse_args(argv)\n"
            "        except SystemExit:\n"
            "            pass\n"
            "print(','.join(m for m in ('torch', 'kornia', 'numpy') if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", out.stdout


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


@pytest.mark.parametrize("module", ["torchocc", "torchocc.camera", "torchocc.gtao", "torchocc.gtso", "torchocc.options",
                                    "torchocc.pipeline", "torchocc.resample", "torchocc.temporal", "torchocc.multibounce",
                                    "torchocc.config", "torchocc.evaluation", "torchocc.reference"])
def test_every_name_in_all_exists(module):
    """``from module import *`` fails on a name that ``__all__`` lists but the module lost (a removed helper
    left in the list, a typo)."""
    import importlib

    mod = importlib.import_module(module)
    missing = [name for name in mod.__all__ if not hasattr(mod, name)]
    assert not missing
    assert len(set(mod.__all__)) == len(mod.__all__)
