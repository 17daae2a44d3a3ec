"""The terms of the expression fit, one file each, behind one interface (``base.FitTerm``)."""
