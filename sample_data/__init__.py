"""Simulated aerial blocks with known truth: the in-memory block (`block`), the renderer and scanner
(`render`), and the generator that writes a complete sample project (`generate`)."""
