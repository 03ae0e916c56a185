"""Open an HTML file in headless Chromium (Debian's ``chromium``) and return the rendered DOM."""

import shutil
import subprocess
import tempfile

import pytest

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run"]


def chromium() -> str:
    """Path of a Chromium executable; skips the test (with the reason) when there is none."""
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        path = shutil.which(name)
        if path:
            return path
    pytest.skip("no Chromium installed (apt-get install -y chromium) to render the report")


def rendered_dom(html_path, *, screenshot=None, timeout: float = 90.0) -> str:
    """The DOM of `html_path` after Chromium has loaded it offline (``--dump-dom``)."""
    exe = chromium()
    with tempfile.TemporaryDirectory() as profile:
        args = [exe, *FLAGS, f"--user-data-dir={profile}"]
        url = html_path.resolve().as_uri()
        dom = subprocess.run([*args, "--dump-dom", url], capture_output=True, text=True, timeout=timeout,
                             check=True).stdout
        if screenshot is not None:
            subprocess.run([*args, f"--screenshot={screenshot}", "--window-size=1200,2000", url],
                           capture_output=True, timeout=timeout, check=True)
    return dom
