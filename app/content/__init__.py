"""Content to project: an image, symbols placed in the plane frame (mm), a metric grid.

Every content renders onto a :class:`app.warp.ContentGrid` (the correction area in
content pixels) as a BGR uint8 image; the pre-warp then maps it onto the surface.

    from app.content import GridContent, ImageContent, Symbol, SymbolScene
"""

from app.content.render import (GridContent, ImageContent, Symbol, SymbolScene, content_from_json, dots_scene,
                                load_symbol, symbol_names)

__all__ = ["GridContent", "ImageContent", "Symbol", "SymbolScene", "content_from_json", "dots_scene",
           "load_symbol", "symbol_names"]
