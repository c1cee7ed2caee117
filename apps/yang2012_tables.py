"""The published numbers of Yang, Chen and Yin (2012), Tables 2-3, for the reproduction in
``apps/reproduce_yang2012.py`` (paper tables live here, not in the library)."""

YANG2012_TABLES = {
    "polynomial": {
        "gradient 2": ((1.0894, 0.0572, 0.0796), (7.3141, 0.1302, 0.1788)),
        "gradient 4": ((0.0190, 0.0047, 0.0060), (0.2177, 0.0043, 0.0095)),
        "algebraic 2": ((1.1113, 0.0730, 0.0946), (7.5956, 0.0801, 0.1352)),
        "algebraic 4": ((0.0191, 0.0052, 0.0066), (0.2189, 0.0055, 0.0107)),
        "slope 4 (paper)": ((0.0193, 0.0019, 0.0031), (0.2245, 0.0020, 0.0029)),
    },
    "equidistant": {
        "gradient 2": ((0.6843, 0.0364, 0.0538), (1.8364, 0.0638, 0.0881)),
        "gradient 4": ((0.0997, 0.0072, 0.0412), (0.1307, 0.0152, 0.0420)),
        "algebraic 2": ((0.7627, 0.0246, 0.0670), (1.9312, 0.0449, 0.0680)),
        "algebraic 4": ((0.0997, 0.0070, 0.0408), (0.1208, 0.0156, 0.0428)),
        "slope 4 (paper)": ((0.1157, 0.0031, 0.0150), (0.1377, 0.0042, 0.0202)),
    },
}


# What the paper states about its set-up (section 3), and what it does not.
YANG2012_STATED = {
    "lenses": "grid images through a polynomial-distortion lens (Table 2) and an equidistant fisheye (Table 3)",
    "samples_per_line": 8,
    "grey_threshold": 40,
    "pair_tolerance_px": 0.3,
    "models": "correction polynomials of 2nd order (k2) and 4th order (k2, k4), k0 = 1 while estimating",
    "baselines": "gradient (Devernay & Faugeras 2001), algebraic (Alvarez, Gomez & Sendra 2009)",
}
YANG2012_NOT_STATED = (
    "the distortion strengths of columns A and B",
    "the image size, grid spacing, line width and any noise or blur",
    "the formulas of D, EA and EM (only that D is straightness and EA / EM the mean / max correction error)",
)
