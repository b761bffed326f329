"""21-joint poses -> frames of one dancer (simplified pix2pixHD + Everybody Dance Now),
and the end-to-end music-to-video pipeline."""
