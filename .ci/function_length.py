"""No function in casadical/ is longer than 100 lines (the issue-26 rule; a long function is split by concept)."""

import ast
import pathlib
import sys

LIMIT = 100


def long_functions(root: pathlib.Path) -> list[str]:
    out = []
    for p in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > LIMIT:
                    out.append(f"{p}:{node.lineno}: {node.name} has {n} lines (> {LIMIT}): split it")
    return out


if __name__ == "__main__":
    bad = long_functions(pathlib.Path(__file__).resolve().parents[1] / "casadical")
    print("\n".join(bad) or f"no function over {LIMIT} lines")
    sys.exit(1 if bad else 0)
