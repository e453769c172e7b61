"""Write docs/options.md from the option tables of torchocc/options.py (a test checks it is current).

    python scripts/make_options_md.py
"""

from pathlib import Path

from torchocc.options import markdown

if __name__ == "__main__":
    path = Path(__file__).resolve().parent.parent / "docs" / "options.md"
    path.write_text(markdown())
    print(f"wrote {path.relative_to(Path.cwd()) if path.is_relative_to(Path.cwd()) else path.name}")
