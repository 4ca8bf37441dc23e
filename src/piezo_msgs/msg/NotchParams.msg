# One notch section (paper Eq. 8): N(s) = k (s^2 + 4 pi zeta_n f_n s + 4 pi^2 f_n^2) / (s^2 + 4 pi zeta_d f_d s + 4 pi^2 f_d^2)
float64 zeta_n
float64 f_n_hz                # Hz
float64 zeta_d
float64 f_d_hz                # Hz
float64 k                     # gain; (f_d/f_n)^2 gives unit DC gain
