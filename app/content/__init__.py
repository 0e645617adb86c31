"""Content to project: an image, symbols placed in the plane frame (mm), a metric grid.

Every content renders onto a :class:`app.warp.ContentGrid` (the correction area in
content pixels) as a BGR uint8 image; the pre-warp then maps it onto the surface.

    from app.content import GridContent, ImageContent, Symbol, SymbolScene

The drawing functions (``draw_symbol``, ``draw_layers``, ``draw_polygon``, ``draw_text``,
``draw_image``, ``composite``) are the one symbol renderer, shared with the robot API.
"""

from app.content.render import (GridContent, ImageContent, Symbol, SymbolScene, composite, content_from_json,
                                dots_scene, draw_image, draw_layers, draw_polygon, draw_symbol, draw_text, load_symbol,
                                symbol_names)

__all__ = ["GridContent", "ImageContent", "Symbol", "SymbolScene", "composite", "content_from_json", "dots_scene",
           "draw_image", "draw_layers", "draw_polygon", "draw_symbol", "draw_text", "load_symbol", "symbol_names"]
