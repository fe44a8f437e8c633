"""How the benchmarks print a table: markdown for the README, or one block per row."""

from __future__ import annotations


def print_table(head, rows, markdown: bool, width: int = 26) -> None:
    if markdown:
        print("| " + " | ".join(head) + " |")
        print("|" + "---|" * len(head))
        for row in rows:
            print("| " + " | ".join(row) + " |")
        return
    for row in rows:
        print()
        for h, v in zip(head, row):
            print(f"  {h:{width}s} {v}")
