"""The result viewer: one self-contained HTML page (scan points + registered mesh, orbitable, the mesh
coloured by distance to the scan or by confidence, a legend, stage timings and the quality score).

Torch-free, so the API process builds it (``GET /v1/jobs/{id}/view``) as well as the CLI (``nficp view``).
"""

from .page import ViewInputs, build_html, render_result, write_view  # noqa: F401
