"""TEMPORARY STUB (lead's worktree): replaced by the real kernel."""


def advance(vehicle, k: int) -> None:
    for _ in range(k):
        vehicle.step()


def jit_enabled() -> bool:
    return False
