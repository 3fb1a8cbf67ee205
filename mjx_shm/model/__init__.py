"""The SHM body model, its car mock-up scene and its parameters (Wu 2022, chapter 2).

Public API:
  build, build_xml, write_models, load_model, BODY_XML, SCENE_XML   (builder)
  Params, FixedParams, ParamMap, SETS, get_set, apply_params_mjx, apply_params_mj,
  contact_coefficients, GRID_TABLE, grid_values                      (params)
"""

from mjx_shm.model import anthropometry, names
from mjx_shm.model.builder import BODY_XML, SCENE_XML, build, build_xml, load_model, write_models
from mjx_shm.model.params import (
    GRID_TABLE, SETS, FixedParams, ParamMap, Params, apply_params_mj, apply_params_mjx,
    contact_coefficients, get_set, grid_values,
)

__all__ = [
    "anthropometry", "names", "BODY_XML", "SCENE_XML", "build", "build_xml", "load_model",
    "write_models", "GRID_TABLE", "SETS", "FixedParams", "ParamMap", "Params", "apply_params_mj",
    "apply_params_mjx", "contact_coefficients", "get_set", "grid_values",
]
