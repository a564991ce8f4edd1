"""The HTML report in a real browser: Debian's chromium driven by playwright (never ``playwright install``).

The session fixture finds ``/usr/bin/chromium`` or installs it with apt-get (root only, time-bounded); the test
skips, saying why, only where no browser can be installed.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from playwright.sync_api import sync_playwright

CHROMIUM = "/usr/bin/chromium"
VIEWPORT = {"width": 1280, "height": 800}  # the "first screen" of a laptop
FLAGS = [
    "--no-sandbox",
    "--headless",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
APT_TIMEOUT_S = 900  # apt-get update + install chromium (about 1-3 min with the distribution mirror)


def _chromium() -> str | None:
    found = shutil.which("chromium")
    if found:
        return found
    return CHROMIUM if os.access(CHROMIUM, os.X_OK) else None


@pytest.fixture(scope="session")
def chromium() -> str:
    """Path of a chromium executable, installed with apt-get when missing and possible."""
    path = _chromium()
    if path:
        return path
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        pytest.skip(f"no chromium at {CHROMIUM} and not root, so apt-get cannot install it")
    if shutil.which("apt-get") is None:
        pytest.skip(f"no chromium at {CHROMIUM} and no apt-get to install it")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    try:
        for cmd in (["apt-get", "update"], ["apt-get", "install", "-y", "--no-install-recommends", "chromium"]):
            subprocess.run(cmd, check=True, capture_output=True, timeout=APT_TIMEOUT_S, env=env)
    except subprocess.CalledProcessError as exc:
        tail = (exc.stderr or b"").decode(errors="replace").strip().splitlines()[-1:]
        pytest.skip(f"apt-get could not install chromium: {' '.join(exc.cmd)} failed: {' '.join(tail)}")
    except (subprocess.TimeoutExpired, OSError) as exc:
        pytest.skip(f"apt-get could not install chromium: {exc}")
    path = _chromium()
    if path is None:
        pytest.skip("apt-get installed chromium but no chromium executable was found")
    return path


@pytest.fixture(scope="module")
def html_report(tmp_path_factory) -> Path:
    """``hccbench run`` on the DIPC (two seeds, osc/hqp/hcc), which writes report.md and report.html."""
    out = tmp_path_factory.mktemp("browser")
    cmd = [sys.executable, "-m", "hccbench.cli", "run", "--task", "dipc_paper", "--horizon", "6", "--samples", "8"]
    cmd += ["--seeds", "0,1", "--controller", "osc,hqp,hcc", "--out", str(out), "--plain", "--jobs", "2"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert (out / "report.md").is_file()
    return out / "report.html"


def test_html_report_in_chromium(chromium, html_report, tmp_path):
    md = html_report.with_suffix(".md").read_text(encoding="utf-8")
    n_images = md.count("](plots/")
    assert n_images >= 4
    problems: list[str] = []
    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            str(tmp_path / "profile"),  # a fresh user-data-dir
            executable_path=chromium,
            headless=True,
            args=FLAGS,
            viewport=VIEWPORT,
        )
        try:
            page = ctx.new_page()
            page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
            page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
            page.goto(html_report.as_uri(), wait_until="load")
            images = page.evaluate("Array.from(document.images).map(i => [i.complete, i.naturalWidth, i.alt])")
            box = page.locator("table#headline").bounding_box()
            text = page.locator("table#headline").inner_text()
            title = page.title()
        finally:
            ctx.close()
    assert problems == []
    assert len(images) == n_images  # every plot of the Markdown is in the page ...
    assert all(complete and width > 0 for complete, width, _ in images), images  # ... and loaded
    assert box is not None and box["width"] > 0 and box["height"] > 0
    assert box["x"] >= 0 and box["y"] >= 0
    assert box["x"] + box["width"] <= VIEWPORT["width"] and box["y"] + box["height"] <= VIEWPORT["height"]
    for name in ("osc", "hqp", "hcc", "dipc_paper N=6"):
        assert name in text
    assert title.startswith("hccbench report")
