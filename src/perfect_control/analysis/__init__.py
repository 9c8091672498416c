"""Agreement of controllers with the law (``agreement``, ``report``), verdicts and checks as data
(``verdicts``), and the paper's runs (``paper``).
"""
