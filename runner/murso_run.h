// murso-run's pieces (see murso_run.cpp): declared here so that their contracts are in one place.
#pragma once

#include <array>
#include <map>
#include <stdexcept>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

namespace murso {

// An expected failure: one line on stderr, exit code 2.
struct Error : std::runtime_error {
    explicit Error(const std::string& m) : std::runtime_error(m) {}
};

struct Bundle {
    std::string dir, digest;
    nlohmann::json manifest;
    std::map<std::string, std::string> files;  // every listed file's verified bytes
};

struct Preprocess {
    int width = 0, height = 0;
    bool grayscale = true, pil_bilinear = false;
    float mean[3] = {0, 0, 0}, std[3] = {1, 1, 1};
};

struct Decoding {
    bool uv_logz = false;
    std::vector<std::array<double, 4>> bins;  // empty: the quaternion-regression variant
};

struct Image {  // 8-bit, interleaved (h, w, channels), RGB order
    int width = 0, height = 0, channels = 0;
    std::vector<unsigned char> pixels;
};

struct Pose {
    std::array<float, 4> q;
    std::array<float, 3> t;
};

std::string sha256_hex(const std::string& data);
std::string canonical_manifest(const nlohmann::json& manifest);
std::string bundle_digest(const nlohmann::json& manifest);
nlohmann::json read_manifest(const std::string& bundle);
Bundle verify_bundle(const std::string& bundle, const std::string* expect_digest);
std::array<unsigned char, 32> read_public_key(const std::string& path);
void check_signature(const nlohmann::json& manifest, const std::array<unsigned char, 32>& key, const std::string& where);
Preprocess read_preprocess(const std::string& data, const std::string& where);
Decoding read_decoding(const std::string& data, const std::string& where, size_t n_logits);
Image decode_image(const std::string& path, bool grayscale);
Image pil_resize(const Image& img, int out_w, int out_h);
Image cv_resize(const Image& img, int out_w, int out_h, bool area);
std::vector<float> preprocess(const Image& img, const Preprocess& pre);
std::array<double, 4> top_eigenvector(std::array<std::array<double, 4>, 4> m);
Pose decode_pose(const std::vector<float>& pos, const std::vector<float>& ori, const Decoding& dec);
std::vector<std::string> list_images(const std::string& folder);
std::string csv_field(const std::string& s);
std::string csv_row(const std::string& name, const Pose& pose);

}  // namespace murso
