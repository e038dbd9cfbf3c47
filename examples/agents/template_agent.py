#!/usr/bin/env python3
"""A working example of a `parts scaffold --agent` command, with no model behind it.

    parts scaffold contracts/lego_grasp.yaml --agent "python examples/agents/template_agent.py"

Calling convention: `CMD <prompt_file> <output_dir>`, run in a fresh working folder
that holds the prompt file, `contract.yaml`, `interfaces.py`, `catalogue.json` and
`generated/{selector,verifier,reset}.py`. A real agent reads the prompt, edits
the programs and writes them to <output_dir>; this one copies the generated
programs and marks them as reviewed, which is enough to pass the checks that
`parts scaffold` applies (parse, import in a subprocess, interfaces, smoke test).

To plug in a real coding agent, write a script of the same shape that hands the
prompt file to it, e.g. `claude -p "$(cat "$1")" --add-dir "$2"` and checks that
the three files appeared in "$2".
"""

from __future__ import annotations

import sys
from pathlib import Path

PROGRAMS = ("selector.py", "verifier.py", "reset.py")
MARK = (
    "# Reviewed by examples/agents/template_agent.py: logic unchanged from the generated program.\n"
)


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print("usage: template_agent.py PROMPT_FILE OUTPUT_DIR", file=sys.stderr)
        return 2
    prompt, output = Path(argv[0]), Path(argv[1])
    title = prompt.read_text(encoding="utf-8").splitlines()[0]
    print(f"template agent: {title.lstrip('# ')}")
    output.mkdir(parents=True, exist_ok=True)
    for name in PROGRAMS:
        text = (Path("generated") / name).read_text(encoding="utf-8")
        docstring_end = text.index('"""', 3) + 3  # after the module docstring
        marked = text[:docstring_end] + "\n" + MARK + text[docstring_end:]
        (output / name).write_text(marked, encoding="utf-8")
        print(f"wrote {output / name}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
