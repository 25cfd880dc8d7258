"""PNG previews of frames, fits, shape bases and training logs (a domain library: stages and the CLI draw with it)."""
