"""Whether a run was tampered with: the refused messages of every process, and the status they imply.

Issue 15's rule, kept to one function for issue 17's status decision to fold in: a run with any
refused message, or a non-finite state, or a duplicate run id, is not "ok". Refusals come from every
process's own count, by the key they came on (the sender: under the secure default, the only
identity allowed to put on that key); summary.json keeps them both ways:

- ``refused``: by receiving process, ``{"f1": {"<kind>": {"<reason>": n}}, ..., "server": {...}}``;
- ``refused_from``: by sender, the same shape: whose messages were refused, and why.
"""

from __future__ import annotations

__all__ = ["merge_refusals", "tampering_status"]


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


def tampering_status(summary: dict) -> tuple[str, str | None, list[str]]:
    """(status, cause, the followers named) for a run's summary; ``status`` is the run's own unless the
    run was tampered with: "failed" for a non-finite state or a duplicate run id, "degraded" for
    refused messages (naming their senders; a run that failed anyway stays "failed", with the cause)."""
    status = summary.get("status", "failed")
    if not summary.get("finite", True):
        return "failed", "a non-finite value reached the state", []
    if summary.get("duplicate_run_id"):
        return "failed", summary.get("error") or "duplicate run id", []
    sent = summary.get("refused_from") or {}
    senders = sorted(s for s, kinds in sent.items() if any(sum(r.values()) for r in kinds.values()))
    if not senders:
        return status, None, []
    parts = [f"{s} ({', '.join(f'{kind}: ' + ', '.join(f'{r} x{n}' for r, n in sorted(reasons.items())) for kind, reasons in sorted(sent[s].items()))})"
             for s in senders]
    followers = [s for s in senders if s.startswith("f")]
    return ("degraded" if status == "ok" else status), "refused messages from " + "; ".join(parts), followers
