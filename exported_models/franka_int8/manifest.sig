{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "ff23f9af9698a1bcac5eed81c683ed7abd9985656af324d7fc2616292c73c7b9",
  "key_id": "287ea0ee70e4b1e8",
  "signature": "jb252poGNQGZrFpX+QLvnHgjqbzOVcXjzbK+WS7JtbzAxfMIEmvqe0G2DK08psjutTyjOr9BxfNyaLIyYqaTAA=="
}
