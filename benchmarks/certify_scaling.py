"""Certify the paper's cascade for growing N; prints seconds per stage (identical subsystems cached)."""

import sys
import time

from designer import cascade, certify, eta_bound


def main(sizes=(3, 100, 1000)):
    print(f"{'pairs':>6} {'systems':>8} {'distinct':>8} {'build s':>8} {'certify s':>10} {'η s':>7} {'ρ(A⁻¹B)':>9}")
    for N in sizes:
        t0 = time.perf_counter()
        net = cascade(N)
        t1 = time.perf_counter()
        cert = certify(net)
        t2 = time.perf_counter()
        eta_bound(cert.arrays(), net.names, net.edges(), tau=0.1, epsilon=0.7, omega=0.1)
        t3 = time.perf_counter()
        print(f"{N:6d} {len(net):8d} {cert.stats['distinct']:8d} {t1 - t0:8.2f} {t2 - t1:10.2f} {t3 - t2:7.3f} "
              f"{cert.smallgain.rho:9.4f}")


if __name__ == "__main__":
    main(tuple(int(a) for a in sys.argv[1:]) or (3, 100, 1000))
