# Bouc-Wen hysteresis (paper Eq. 1/3): y = d V - h, dh = alpha dV - beta |dV| h - gamma dV |h|
float64 alpha_um_per_v        # um/V
float64 beta_per_v            # 1/V
float64 gamma_per_v           # 1/V
float64 d_um_per_v            # piezoelectric coefficient, um/V
