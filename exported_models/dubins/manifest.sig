{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "ed7592d1b1bec71b4209128d512c9311e27fd44f3e067ddf4075a0860af26c93",
  "key_id": "8ab435ed14df16e0",
  "signature": "8MFy1MCFF725P2dZfw5k0RHGis1O1wDPwYyvd9ykH7vs2TGk69UBdTdHygsooJNMqGC4/Vi0mJkHBYStFn+fDw=="
}
