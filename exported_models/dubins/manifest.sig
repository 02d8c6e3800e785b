{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "ed7592d1b1bec71b4209128d512c9311e27fd44f3e067ddf4075a0860af26c93",
  "key_id": "2a765bda3671f2a9",
  "signature": "U9UnXpvbjw3JoT36G9oadR+3nPw+RUjdB01YUy2gZuVVqR48NGDxZYrvGGNLDht9jmz+3p5f/qGD1C4c2J7wBg=="
}
