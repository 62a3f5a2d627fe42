#!/usr/bin/env python3
"""Put a Markdown section into a report, replacing the one with the same heading.

    scripts/report_section.py REPORT < SECTION
    scripts/report_section.py --head REPORT < TEXT

SECTION's first line is its `## ` heading; the old section runs from that
heading to the next `## ` one (or the end). Without one, SECTION is appended.
With --head, TEXT replaces what comes before the report's first `## ` heading
(`just train`'s evaluation, above the sections the other scripts keep).
"""
import sys

head_only = sys.argv[1] == "--head"
path = sys.argv[-1]
section = sys.stdin.read().rstrip("\n") + "\n"
head = section.splitlines()[0]
try:
    text = open(path).read()
except FileNotFoundError:
    text = ""
if head_only:
    first = text.find("\n## ")
    text = section + ("\n" + text[first + 1:] if first >= 0 else "")
elif head + "\n" in text:
    start = text.index(head + "\n")
    nxt = text.find("\n## ", start + 1)
    text = text[:start] + section + ("\n" + text[nxt + 1:] if nxt >= 0 else "")
else:
    text = text.rstrip("\n") + "\n\n" + section
open(path, "w").write(text)
