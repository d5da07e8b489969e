"""Sphinx extension: keep the offline book free of what would load from the internet.

Jupyter Book 1 always loads sphinx-thebe (live code through Binder). This book does not use it,
and its inline configuration script is emitted twice per page, which the browser reports as an
error ("Identifier 'THEBE_JS_URL' has already been declared"). Drop its scripts and styles.
"""

from __future__ import annotations


def _is_thebe(asset) -> bool:
    name = str(getattr(asset, "filename", "") or "")
    body = str(getattr(asset, "attributes", {}).get("body", ""))
    return "thebe" in name or "THEBE_JS_URL" in body


def drop_thebe(app, pagename, templatename, context, doctree) -> None:
    for key in ("script_files", "css_files"):
        if key in context:
            context[key] = [asset for asset in context[key] if not _is_thebe(asset)]


def setup(app):
    app.connect("html-page-context", drop_thebe, priority=900)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
