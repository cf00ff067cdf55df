"""The fitter: normals and the automatic start, residuals, solver glue and results."""
