"""Camera rendering: camera specs and CameraInfo numbers (camera.py), the plug-in Renderer
interface (interface.py) and its reference implementation, a numba rasterizer over per-scene
primitives (rasterizer.py, primitives.py, appearance.py, config.py). `bench.py` measures it,
`contact_sheet.py` shows example frames next to a bird's-eye view of the same states."""
