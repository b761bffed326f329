"""21-joint poses -> frames of one dancer (simplified pix2pixHD + Everybody Dance Now),
and the end-to-end music-to-video pipeline."""

__all__ = ["DanceResult", "Pipeline", "Renderer"]


def __getattr__(name):
    # Lazy, so that light commands (`dance2video features`) start without importing torch.
    if name in ("Pipeline", "DanceResult"):
        from renderer.app import pipeline

        return getattr(pipeline, name)
    if name == "Renderer":
        from renderer.render import Renderer

        return Renderer
    raise AttributeError(f"module 'renderer' has no attribute {name!r}")
