"""The sweep report renders in headless Chromium (Debian's `chromium` package).

Slow: it runs a tiny sweep and starts a browser. `make test-slow` installs
Chromium when it is missing and runs it; without Chromium the test fails, it
never skips.
"""

import shutil
import subprocess

import pytest
from test_sweep import BANDIT_FIGURES, TINY

from rewardrisk.experiments.config import load_config
from rewardrisk.experiments.report import write_report
from rewardrisk.experiments.sweep import sweep

pytestmark = pytest.mark.slow
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def test_report_renders_in_headless_chromium(tmp_path):
    if CHROMIUM is None:
        pytest.fail("chromium is not installed; `make test-slow` installs it (apt-get install chromium)")
    config_path = tmp_path / "tiny.toml"
    config_path.write_text(TINY)
    out = tmp_path / "out"
    sweep(load_config(config_path), out, progress=False, echo=lambda _: None)
    page = write_report(out)
    shot = tmp_path / "report.png"
    profile = tmp_path / "profile"
    common = [CHROMIUM, *FLAGS, f"--user-data-dir={profile}"]
    subprocess.run(
        [*common, f"--screenshot={shot}", "--window-size=1280,2400", page.as_uri()],
        check=True,
        capture_output=True,
        timeout=120,
    )
    png = shot.read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 50_000  # a page with figures, not a blank one
    dom = subprocess.run(
        [*common, "--dump-dom", page.as_uri()], check=True, capture_output=True, text=True, timeout=120
    ).stdout
    assert "Trained objective next to the optimum" in dom and dom.count("<img") == len(BANDIT_FIGURES)
    for kind in BANDIT_FIGURES:  # every figure, the new ones included, under its name
        assert f'alt="{kind.replace("-", " ")}"' in dom
    assert "rcvar-ppo/alpha=0.5/seed=1" in dom
