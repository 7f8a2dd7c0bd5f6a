"""What this process's policy clients sent: images by form, turns resent (their metrics)."""

from prometheus_client import REGISTRY


def images_sent() -> dict[str, float]:
    """The images sent to policies so far, by form (`data`, `uuid`), and the turns resent."""
    counts = {
        form: REGISTRY.get_sample_value("hypereyes_policy_images_total", {"form": form}) or 0.0
        for form in ("data", "uuid")
    }
    counts["resends"] = REGISTRY.get_sample_value("hypereyes_policy_media_resends_total") or 0.0
    return counts


def spent(before: dict[str, float]) -> dict[str, float]:
    """What was sent since `before` (an earlier `images_sent()`)."""
    return {key: value - before[key] for key, value in images_sent().items()}
