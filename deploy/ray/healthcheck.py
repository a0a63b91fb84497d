#!/usr/bin/env python3
"""Container health check for Ray nodes: exit 0 when URL answers HTTP 200, else 1.

Ray 2.61 protects its HTTP endpoints with token authentication, so the request carries
``Authorization: Bearer $RAY_AUTH_TOKEN`` when that variable is set (or the token file named by
``RAY_AUTH_TOKEN_PATH``). Used by docker-compose.yml for the head (job API) and workers (metrics
agent); standard library only, so it adds nothing to the image.
"""

from __future__ import annotations

import os
import sys
import urllib.request


def token() -> str | None:
    tok = os.environ.get("RAY_AUTH_TOKEN")
    path = os.environ.get("RAY_AUTH_TOKEN_PATH")
    if not tok and path:
        with open(path, encoding="utf-8") as fh:
            tok = fh.read().strip()
    return tok or None


def main(argv: list[str]) -> int:
    url = argv[1] if len(argv) > 1 else "http://127.0.0.1:8265/api/version"
    tok = token()
    req = urllib.request.Request(url, headers={"Authorization": f"Bearer {tok}"} if tok else {})
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return 0 if r.status == 200 else 1
    except OSError as e:
        print(f"unhealthy: {url}: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main(sys.argv))
