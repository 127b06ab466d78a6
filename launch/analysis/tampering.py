"""Whether a run was tampered with: the refused messages of every process, and the status they imply.

A run with any refused message is not "ok": the verdict's ``no_refusals`` claim fails (a non-finite
state or a duplicate run id fails the run: launch.analysis.verdict.judge). Refusals come from every
process's own count, by the key they came on (the sender: under the secure default, the only
identity allowed to put on that key); summary.json keeps them both ways:

- ``refused``: by receiving process, ``{"f1": {"<kind>": {"<reason>": n}}, ..., "server": {...}}``;
- ``refused_from``: by sender, the same shape: whose messages were refused, and why.
"""

from __future__ import annotations

__all__ = ["merge_refusals", "tampering"]


def merge_refusals(by_receiver: dict[str, dict]) -> tuple[dict, dict]:
    """``{receiver: {sender: {kind: {reason: n}}}}`` -> (refused by receiver, refused by sender)."""
    received: dict = {}
    sent: dict = {}
    for receiver, senders in sorted(by_receiver.items()):
        for sender, kinds in sorted((senders or {}).items()):
            for kind, reasons in kinds.items():
                for reason, n in reasons.items():
                    for out, who in ((received, receiver), (sent, sender)):
                        slot = out.setdefault(who, {}).setdefault(kind, {})
                        slot[reason] = slot.get(reason, 0) + n
    return received, sent


def tampering(summary: dict) -> dict | None:
    """``{"cause", "followers"}`` of a run whose processes refused messages (naming the senders whose
    messages were refused, and why), else None. The run's status is the verdict's (its ``no_refusals``
    claim fails): launch.analysis.verdict."""
    sent = summary.get("refused_from") or {}
    senders = sorted(s for s, kinds in sent.items() if any(sum(r.values()) for r in kinds.values()))
    if not senders:
        return None
    parts = [f"{s} ({', '.join(f'{kind}: ' + ', '.join(f'{r} x{n}' for r, n in sorted(reasons.items())) for kind, reasons in sorted(sent[s].items()))})"
             for s in senders]
    return {"cause": "refused messages from " + "; ".join(parts), "followers": [s for s in senders if s.startswith("f")]}
