"""The algorithm: `system.SlamSystem` (one frame through tracking and mapping), `tracker`, `mapper`,
`neural_map` (hashMV + VDF rendered together) and `rays`. Nothing here knows about run folders."""

__all__: list[str] = []
