"""Write one `## ` section of a shared Markdown document (docs/benchmarks.md, docs/results.md).

Each area owns one section; a script that measures something replaces its own section with what
it measured and leaves every other section as it was. A missing document is created with a
`# title` line, the title its file's name (`benchmarks.md`: "Benchmarks"); a missing section is
appended.
"""

from __future__ import annotations

from pathlib import Path


def replace_section(path: str | Path, heading: str, body: str) -> None:
    """Make `## heading` of `path` hold `body` (Markdown, without the heading line)."""
    if not heading or "\n" in heading:
        raise ValueError(f"a section heading is one line, got {heading!r}")
    path = Path(path)
    text = path.read_text() if path.exists() else f"# {path.stem.capitalize()}\n"
    lines = text.splitlines()
    marker = f"## {heading}"
    section = [marker, "", *body.strip("\n").splitlines(), ""]
    if marker in lines:
        start = lines.index(marker)
        end = next(
            (i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")), len(lines)
        )
        lines[start:end] = section
    else:
        if lines and lines[-1].strip():
            lines.append("")
        lines.extend(section)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines).rstrip("\n") + "\n")


def publish(path: str | Path, heading: str, body: str, *, write: bool = True) -> None:
    """Print `body`, and with `write` make it `## heading` of `path`: what every script does
    with the table it measured."""
    print(body, flush=True)
    if write:
        replace_section(path, heading, body)
