"""Headless Chromium for the dashboard's tests: Debian's ``chromium`` driven through its ``chromium-driver`` by
Selenium (``make sysdeps`` installs both, requirements.txt pins Selenium); nothing is downloaded."""

from __future__ import annotations

import contextlib
import shutil

CHROMIUM, DRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"


def unavailable() -> str:
    """Why headless Chromium cannot be driven here ('' when it can)."""
    missing = [p for p in (CHROMIUM, DRIVER) if shutil.which(p) is None]
    if missing:
        return f"{', '.join(missing)} not installed: make sysdeps installs Debian's chromium and chromium-driver"
    return ""


@contextlib.contextmanager
def chromium(width: int = 1500, height: int = 1000):
    """A headless Chromium session that keeps the page's console messages (``driver.get_log('browser')``)."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for argument in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                     f"--window-size={width},{height}", "--allow-file-access-from-files"):
        options.add_argument(argument)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(DRIVER), options=options)
    try:
        yield driver
    finally:
        driver.quit()
