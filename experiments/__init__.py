"""The paper's experiments, run through caldec's own code (in process and over HTTP)."""
