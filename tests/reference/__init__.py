"""Literal, independent transcriptions of the paper's formulas, used as test oracles."""
