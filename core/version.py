"""The installed qnav version (what ``qnav --version``, model metadata and every summary record)."""

from __future__ import annotations

from importlib import metadata


def qnav_version() -> str:
    try:
        return metadata.version("qnav")
    except metadata.PackageNotFoundError:  # running from a source tree without installing
        return "0+unknown"
