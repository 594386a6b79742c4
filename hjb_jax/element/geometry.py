"""Element shapes in one import: the pytrees (``shapes``), their validated construction
(``shape_make``) and their JSON form (``shape_io``)."""

from hjb_jax.element.shape_io import shape_from_dict, shape_to_dict
from hjb_jax.element.shape_make import make_shape, random_polygon
from hjb_jax.element.shapes import AbstractShape, Circle, Polygon, Rectangle, Shape, sdf_of

__all__ = ["AbstractShape", "Circle", "Polygon", "Rectangle", "Shape", "make_shape", "random_polygon",
           "sdf_of", "shape_from_dict", "shape_to_dict"]
