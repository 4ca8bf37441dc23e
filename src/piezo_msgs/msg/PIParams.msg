# PI feedback (paper Eq. 9): C(s) = kp + ki / s, acting on e = y_r - y in um, output in V.
string ANTI_WINDUP_CONDITIONAL = "conditional"
string ANTI_WINDUP_BACK_CALCULATION = "back_calculation"
float64 kp                    # V/um
float64 ki                    # V/(um s)
string anti_windup            # one of the ANTI_WINDUP_* values
float64 kb                    # back-calculation gain, 1/s (unused for "conditional")
float64 u_fb_min_v            # limits of the feedback output, V
float64 u_fb_max_v
