"""Look at an HTML file in a real headless browser (helper for tests; not a test module).

The browser is the system's Chromium driven by the system's chromedriver through selenium
(Debian: ``apt-get install chromium chromium-driver``; ``pip install -e ".[test]"`` installs
selenium). Nothing is downloaded: a browser that fetches its own build cannot work offline.

Use it from a test module in ``tests/`` (pytest puts that folder on ``sys.path``)::

    from browser import inspect_page, require_browser

    def test_report_renders(tmp_path):
        require_browser()
        page = inspect_page(tmp_path / "report.html", tmp_path / "report.png")
        assert page.broken_images == [] and page.console_errors == []
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

#: Tallest window (CSS px) used for the full-page screenshot; headless Chromium refuses
#: windows much taller than about 24000 px, and longer pages are cut here.
MAX_SCREENSHOT_HEIGHT = 20000

#: Chromium flags: headless, no sandbox (CI runs as root), no GPU, no /dev/shm reliance.
CHROMIUM_FLAGS = ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage")

_IMAGES_JS = """
return Array.from(document.images).map(function (im) {
    return {src: (im.currentSrc || im.src || '').slice(0, 60), natural_width: im.naturalWidth,
            natural_height: im.naturalHeight, complete: im.complete};
});
"""
_PAGE_HEIGHT_JS = (
    "return Math.max(document.body ? document.body.scrollHeight : 0,"
    " document.documentElement.scrollHeight);"
)
_READY_JS = "return document.readyState === 'complete';"
_IMAGES_DONE_JS = "return Array.from(document.images).every(function (im) { return im.complete; });"


@dataclass
class PageReport:
    """What the browser saw on one page.

    Attributes
    ----------
    images : list of dict
        One dict per ``<img>`` in document order, with keys ``src`` (the first 60 characters
        of its source), ``natural_width``, ``natural_height`` (px; 0 when it did not decode)
        and ``complete`` (the browser finished with it, loaded or failed).
    broken_images : list of dict
        The entries of `images` whose ``natural_width`` is 0: missing files, undecodable data
        and images still loading when the wait ran out.
    console_errors : list of str
        Browser log messages at level SEVERE: ``console.error`` calls, uncaught exceptions and
        unhandled promise rejections, and failed resource loads (e.g. a missing file), each as
        Chromium words it (``"file:///.../report.html 5:16 \\"boom\\""``).
    title : str
        ``document.title``.
    screenshot : pathlib.Path
        The full-page PNG that was written.
    """

    images: list[dict] = field(default_factory=list)
    broken_images: list[dict] = field(default_factory=list)
    console_errors: list[str] = field(default_factory=list)
    title: str = ""
    screenshot: Path = Path()


def browser_available() -> str | None:
    """Say whether `inspect_page` can run here.

    Returns
    -------
    str or None
        None when ``chromium``, ``chromedriver`` (both on ``PATH``) and the ``selenium``
        package are all present; otherwise one line naming what is missing and how to get it.
    """
    missing = [name for name in ("chromium", "chromedriver") if shutil.which(name) is None]
    if importlib.util.find_spec("selenium") is None:
        missing.append("the selenium package")
    if not missing:
        return None
    return (
        f"headless browser unavailable: {', '.join(missing)} missing (apt-get install chromium "
        'chromium-driver; pip install -e ".[test]")'
    )


def require_browser() -> None:
    """Skip the calling test when there is no browser, or fail it in CI.

    Locally a missing browser is a skip that says what is missing; when the environment
    variable ``CI`` is ``true`` the browser must be there (``.ci/run`` installs it), so its
    absence fails the test instead of hiding it.
    """
    __tracebackhide__ = True
    reason = browser_available()
    if reason is None:
        return
    if os.environ.get("CI") == "true":
        pytest.fail(reason)
    pytest.skip(reason)


def _wait_for(driver, script: str, timeout: float) -> bool:
    """Poll `script` in the page until it returns true or `timeout` s pass; report which."""
    deadline = time.monotonic() + timeout
    while True:
        if driver.execute_script(script):
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.05)


def _fit_window(driver, width: int) -> None:
    """Make the viewport as tall as the page (up to `MAX_SCREENSHOT_HEIGHT`)."""
    # The headless window's outer height includes ~143 px of (invisible) browser frame.
    frame = driver.execute_script("return window.outerHeight - window.innerHeight;")
    page = driver.execute_script(_PAGE_HEIGHT_JS)
    viewport = max(1, min(int(page), MAX_SCREENSHOT_HEIGHT))
    if viewport != driver.execute_script("return window.innerHeight;"):
        driver.set_window_size(width, viewport + int(frame))


def inspect_page(
    html_path: str | os.PathLike,
    screenshot_path: str | os.PathLike,
    *,
    width: int = 1400,
    height: int = 1000,
    timeout: float = 20.0,
) -> PageReport:
    """Open an HTML file in headless Chromium and report its images, errors and looks.

    The page is loaded from a ``file://`` URL. After ``document.readyState`` is
    ``complete``, the window is made as tall as the page (so lazy images load too), every
    ``<img>`` is waited for until it is ``complete``, and a full-page screenshot is written.
    The waits are bounded by `timeout`; what is still loading then counts as broken. The
    browser is always shut down, also on errors.

    Parameters
    ----------
    html_path : str or os.PathLike
        The HTML file to open.
    screenshot_path : str or os.PathLike
        Where to write the full-page PNG (its folder must exist).
    width : int, optional
        Window width in CSS px.
    height : int, optional
        Initial window height in CSS px; the screenshot covers the whole page regardless, up
        to `MAX_SCREENSHOT_HEIGHT`.
    timeout : float, optional
        Seconds to wait for the page load, and again for its images.

    Returns
    -------
    PageReport
        Images, broken images, console errors, title and the screenshot's path.

    Raises
    ------
    FileNotFoundError
        If `html_path` does not exist.
    RuntimeError
        If selenium, chromium or chromedriver is missing (see `browser_available`).
    """
    html = Path(html_path).resolve()
    if not html.is_file():
        raise FileNotFoundError(html)
    reason = browser_available()
    if reason is not None:
        raise RuntimeError(reason)
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    for flag in CHROMIUM_FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--window-size={width},{height}")
    options.binary_location = shutil.which("chromium")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    service = Service(executable_path=shutil.which("chromedriver"))
    shot = Path(screenshot_path)
    driver = webdriver.Chrome(service=service, options=options)
    try:
        driver.set_page_load_timeout(timeout)
        driver.get(html.as_uri())
        _wait_for(driver, _READY_JS, timeout)
        _fit_window(driver, width)
        _wait_for(driver, _IMAGES_DONE_JS, timeout)
        _fit_window(driver, width)  # loaded images may have changed the page's height
        images = driver.execute_script(_IMAGES_JS)
        title = driver.title
        if not driver.save_screenshot(str(shot)):
            raise RuntimeError(f"chromium wrote no screenshot to {shot}")
        logs = driver.get_log("browser")
    finally:
        driver.quit()
    errors = [entry["message"] for entry in logs if entry.get("level") == "SEVERE"]
    return PageReport(
        images=images,
        broken_images=[im for im in images if im["natural_width"] == 0],
        console_errors=errors,
        title=title,
        screenshot=shot,
    )
