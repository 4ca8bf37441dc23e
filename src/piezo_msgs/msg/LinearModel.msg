# Linear non-hysteretic dynamics G(s) = num(s)/den(s), continuous time, coefficients in descending powers of s.
float64[] num
float64[] den
float64 f_n_hz                # first-mode natural frequency, Hz
float64 zeta                  # first-mode damping ratio
