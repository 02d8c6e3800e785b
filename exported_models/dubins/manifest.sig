{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "ed7592d1b1bec71b4209128d512c9311e27fd44f3e067ddf4075a0860af26c93",
  "key_id": "287ea0ee70e4b1e8",
  "signature": "opLsOSOmH3KxvA39meXm3FjxzV7vhHXGW0qEC89rjHwB8wt2DRCSoP1DkHbZg54aU4XiIyoj7T6sl5i32lM9DQ=="
}
