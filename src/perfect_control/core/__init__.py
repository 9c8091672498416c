"""The plant and the closed-form law: ``Plant`` (eq. 1, free response eq. 21), the rank rule and the inverses
(eq. 7), the diagnosis (Theorems 1-2), ``PerfectControl`` (eqs. 4, 13, Theorem 3), ``simulate``, the paper's
examples and seeded random plant families. Depends on nothing above it.
"""
